"""The paper's two examples, with their nominal/actual parameters, set-ups and gains."""

from smcjax.systems.registry import (
    PAPER_EXAMPLES as PAPER_EXAMPLES,
    PaperExample as PaperExample,
    get_example as get_example,
)
from smcjax.systems.spherical_pendulum import (
    CircularOrbit as CircularOrbit,
    SphericalPendulum as SphericalPendulum,
)
from smcjax.systems.triple_pendulum import (
    MassOneEnergy as MassOneEnergy,
    TriplePendulum as TriplePendulum,
)
