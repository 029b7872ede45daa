"""Types of the scene builders' parameters: the limits a value is checked against before any geometry is
computed (``register`` turns a builder's signature into a pydantic model; NaN and infinity are refused)."""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from ..scene import H_OVER_DX_RANGE

#: 2 or 3 dimensions
Dim = Literal[2, 3]
#: a length, speed, density, factor ... > 0
Positive = Annotated[float, Field(gt=0)]
#: a viscosity, amplitude ... >= 0
NonNegative = Annotated[float, Field(ge=0)]
#: a fraction of dx or of rho0 in [0, 1)
Fraction = Annotated[float, Field(ge=0, lt=1)]
#: a count of particles, rows or cells >= 1
Count = Annotated[int, Field(ge=1)]
#: lattice intervals across a channel >= 2
Intervals = Annotated[int, Field(ge=2)]
#: smoothing length over spacing, in the range a Scene supports
HOverDx = Annotated[float, Field(ge=H_OVER_DX_RANGE[0], le=H_OVER_DX_RANGE[1])]
#: a random seed (numpy's default_rng takes >= 0)
Seed = Annotated[int, Field(ge=0)]
