"""Monte-Carlo robustness sweeps: configuration (``config``), evaluation of chunks (``evaluate``), the
sweep folder (``store``), summaries (``summary``), data-frame export (``export``), Dask (``distributed``)
and the driver :func:`run_sweep` (``run``).
"""

from smcjax.studies.sweep.run import LANES as LANES
from smcjax.studies.sweep.run import ChunkEvaluator as ChunkEvaluator
from smcjax.studies.sweep.run import ChunkLayout as ChunkLayout
from smcjax.studies.sweep.run import IncompleteSweepError as IncompleteSweepError
from smcjax.studies.sweep.run import SweepResult as SweepResult
from smcjax.studies.sweep.run import assumption_flags as assumption_flags
from smcjax.studies.sweep.run import load_results as load_results
from smcjax.studies.sweep.run import merge_sweep as merge_sweep
from smcjax.studies.sweep.run import print_summary as print_summary
from smcjax.studies.sweep.run import run_sweep as run_sweep
from smcjax.studies.sweep.run import shard_chunks as shard_chunks
from smcjax.studies.sweep.run import summarize_sweep as summarize_sweep
from smcjax.studies.sweep.run import use_cpu_devices as use_cpu_devices
