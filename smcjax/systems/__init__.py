"""The paper's two examples, with their nominal/actual parameters, set-ups and gains."""

from smcjax.systems.registry import PAPER_EXAMPLES as PAPER_EXAMPLES
from smcjax.systems.registry import PaperExample as PaperExample
from smcjax.systems.registry import get_example as get_example
from smcjax.systems.spherical_pendulum import CircularOrbit as CircularOrbit
from smcjax.systems.spherical_pendulum import SphericalPendulum as SphericalPendulum
from smcjax.systems.triple_pendulum import MassOneEnergy as MassOneEnergy
from smcjax.systems.triple_pendulum import TriplePendulum as TriplePendulum
