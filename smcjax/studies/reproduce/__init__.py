"""The paper's reproduction (Sect. 4): the runs and the paper's numbers (``runs``), the claim checks
(``claims``) and the report writers with :func:`reproduce` (``report``).
"""

from smcjax.studies.reproduce.claims import SPHERICAL_CLAIMS as SPHERICAL_CLAIMS
from smcjax.studies.reproduce.claims import TRIPLE_CLAIMS as TRIPLE_CLAIMS
from smcjax.studies.reproduce.claims import ClaimCheck as ClaimCheck
from smcjax.studies.reproduce.claims import evaluate_claims as evaluate_claims
from smcjax.studies.reproduce.claims import spherical_claims as spherical_claims
from smcjax.studies.reproduce.claims import table1 as table1
from smcjax.studies.reproduce.claims import table1_hypotheses as table1_hypotheses
from smcjax.studies.reproduce.claims import triple_claims as triple_claims
from smcjax.studies.reproduce.report import reproduce as reproduce
from smcjax.studies.reproduce.runs import PAPER_TABLE1 as PAPER_TABLE1
from smcjax.studies.reproduce.runs import TABLE1_COLUMNS as TABLE1_COLUMNS
from smcjax.studies.reproduce.runs import TABLE1_RUNS as TABLE1_RUNS
from smcjax.studies.reproduce.runs import RunSpec as RunSpec
from smcjax.studies.reproduce.runs import Settings as Settings
from smcjax.studies.reproduce.runs import setup_record as setup_record
from smcjax.studies.reproduce.runs import spherical_runs as spherical_runs
from smcjax.studies.reproduce.runs import spherical_specs as spherical_specs
from smcjax.studies.reproduce.runs import triple_runs as triple_runs
from smcjax.studies.reproduce.runs import triple_specs as triple_specs
