"""The paper's two examples (nominal/actual parameters, set-ups, gains) and any other system: MJCF robots
through MuJoCo MJX, task-space requirements, and the SYSTEM resolver of the command line."""

from smcjax.systems.identity import system_from_record as system_from_record
from smcjax.systems.identity import system_key as system_key
from smcjax.systems.identity import system_record as system_record
from smcjax.systems.loader import SystemExample as SystemExample
from smcjax.systems.loader import default_implementation as default_implementation
from smcjax.systems.loader import load_study as load_study
from smcjax.systems.loader import make_example as make_example
from smcjax.systems.loader import mjcf_example as mjcf_example
from smcjax.systems.loader import resolve_system as resolve_system
from smcjax.systems.mjcf import MjcfSystem as MjcfSystem
from smcjax.systems.registry import PAPER_EXAMPLES as PAPER_EXAMPLES
from smcjax.systems.registry import PaperExample as PaperExample
from smcjax.systems.registry import get_example as get_example
from smcjax.systems.spherical_pendulum import CircularOrbit as CircularOrbit
from smcjax.systems.spherical_pendulum import SphericalPendulum as SphericalPendulum
from smcjax.systems.task_space import Circle as Circle
from smcjax.systems.task_space import KinematicChain as KinematicChain
from smcjax.systems.task_space import TaskSpaceTrajectory as TaskSpaceTrajectory
from smcjax.systems.task_space import task_space_constraint as task_space_constraint
from smcjax.systems.triple_pendulum import MassOneEnergy as MassOneEnergy
from smcjax.systems.triple_pendulum import TriplePendulum as TriplePendulum
