"""The paper's reproduction (Sect. 4): run specifications, claim checks and report writers (``run``).
"""

from smcjax.studies.reproduce.run import PAPER_TABLE1 as PAPER_TABLE1
from smcjax.studies.reproduce.run import SPHERICAL_CLAIMS as SPHERICAL_CLAIMS
from smcjax.studies.reproduce.run import TRIPLE_CLAIMS as TRIPLE_CLAIMS
from smcjax.studies.reproduce.run import ClaimCheck as ClaimCheck
from smcjax.studies.reproduce.run import RunSpec as RunSpec
from smcjax.studies.reproduce.run import Settings as Settings
from smcjax.studies.reproduce.run import evaluate_claims as evaluate_claims
from smcjax.studies.reproduce.run import reproduce as reproduce
from smcjax.studies.reproduce.run import setup_record as setup_record
from smcjax.studies.reproduce.run import spherical_claims as spherical_claims
from smcjax.studies.reproduce.run import spherical_runs as spherical_runs
from smcjax.studies.reproduce.run import spherical_specs as spherical_specs
from smcjax.studies.reproduce.run import table1 as table1
from smcjax.studies.reproduce.run import table1_hypotheses as table1_hypotheses
from smcjax.studies.reproduce.run import triple_claims as triple_claims
from smcjax.studies.reproduce.run import triple_runs as triple_runs
from smcjax.studies.reproduce.run import triple_specs as triple_specs
