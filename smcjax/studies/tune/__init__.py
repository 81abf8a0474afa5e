"""Gradient-based gain tuning: the loss, parametrisation and optimiser loop (``training``) and the
tune-then-evaluate study ``smcjax tune`` runs (``evaluation``).
"""

from smcjax.studies.tune.evaluation import heldout_settings as heldout_settings
from smcjax.studies.tune.evaluation import tune_and_evaluate as tune_and_evaluate
from smcjax.studies.tune.training import CAPPED_CONTROLLERS as CAPPED_CONTROLLERS
from smcjax.studies.tune.training import DEFAULT_TUNED as DEFAULT_TUNED
from smcjax.studies.tune.training import DRAW_SPREAD as DRAW_SPREAD
from smcjax.studies.tune.training import GRADIENT_ENGINES as GRADIENT_ENGINES
from smcjax.studies.tune.training import LOSS_TERMS as LOSS_TERMS
from smcjax.studies.tune.training import ROBUST_METRIC as ROBUST_METRIC
from smcjax.studies.tune.training import ROBUST_MODES as ROBUST_MODES
from smcjax.studies.tune.training import TRAINING_DEFAULTS as TRAINING_DEFAULTS
from smcjax.studies.tune.training import GainParametrisation as GainParametrisation
from smcjax.studies.tune.training import LossSpec as LossSpec
from smcjax.studies.tune.training import TuningResult as TuningResult
from smcjax.studies.tune.training import WorstCaseAdversary as WorstCaseAdversary
from smcjax.studies.tune.training import combine_loss as combine_loss
from smcjax.studies.tune.training import draw_box as draw_box
from smcjax.studies.tune.training import evaluate as evaluate
from smcjax.studies.tune.training import gains_command as gains_command
from smcjax.studies.tune.training import make_batch_loss as make_batch_loss
from smcjax.studies.tune.training import per_draw_terms as per_draw_terms
from smcjax.studies.tune.training import reduce_draws as reduce_draws
from smcjax.studies.tune.training import reference_scales as reference_scales
from smcjax.studies.tune.training import s_gain as s_gain
from smcjax.studies.tune.training import sample_draws as sample_draws
from smcjax.studies.tune.training import training_defaults as training_defaults
from smcjax.studies.tune.training import training_plan as training_plan
from smcjax.studies.tune.training import training_settings as training_settings
from smcjax.studies.tune.training import tune as tune
