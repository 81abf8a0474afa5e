"""The sample-rate study (issue 21): the largest sample period at which a controller still works
over a set of draws, by a bisection batched over the draws (:mod:`.search`)."""

from smcjax.studies.sample_rate.search import DEFAULT_FACTOR as DEFAULT_FACTOR
from smcjax.studies.sample_rate.search import DEFAULT_RTOL as DEFAULT_RTOL
from smcjax.studies.sample_rate.search import DEFAULT_START as DEFAULT_START
from smcjax.studies.sample_rate.search import SampleRateResult as SampleRateResult
from smcjax.studies.sample_rate.search import continuous_errors as continuous_errors
from smcjax.studies.sample_rate.search import evaluate_period as evaluate_period
from smcjax.studies.sample_rate.search import find_max_sample_period as find_max_sample_period

__all__ = ["DEFAULT_FACTOR", "DEFAULT_RTOL", "DEFAULT_START", "SampleRateResult", "continuous_errors",
           "evaluate_period", "find_max_sample_period"]
