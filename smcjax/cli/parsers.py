"""Every ``smcjax`` parser, JAX-free: ``smcjax --help`` and ``smcjax run --help`` answer before JAX loads.

The subcommand implementations (:mod:`smcjax.cli.run`, ``sweep``, ``merge``, ``reproduce``, ``tune``,
``worst_case``, ``describe``) import JAX and the studies; each parser's ``func`` is a :class:`Lazy`
reference to its command that imports the module only when the command runs.  The name lists the
options offer (systems, controllers, solvers, distributions, loss terms, metrics) are spelled out
here; ``tests/test_cli.py`` checks them against the library's own tables.
"""

from __future__ import annotations

import argparse
import importlib
import re

#: the paper's systems (smcjax.systems.PAPER_EXAMPLES)
PAPER_SYSTEMS = ("spherical-pendulum", "triple-pendulum")
#: smcjax.control.controllers.CONTROLLERS
CONTROLLER_NAMES = ("none", "pid", "sign-smc", "diag-smc", "matrix-smc", "boundary-layer-smc", "super-twisting",
                    "adaptive-diag-smc", "adaptive-matrix-smc")
#: smcjax.closedloop.settings.SOLVERS
SOLVER_NAMES = ("dopri5", "tsit5", "dopri8", "bosh3", "heun", "euler", "kvaerno3", "kvaerno5")
#: smcjax.studies.uncertainty.DISTRIBUTIONS
DISTRIBUTION_NAMES = ("uniform", "normal")
#: smcjax.studies.tune.LOSS_TERMS
LOSS_TERM_NAMES = ("ise", "max_error", "effort", "chattering")
#: smcjax.studies.worst_case_search.WORST_CASE_METRICS
WORST_CASE_METRIC_NAMES = ("max_abs_error", "control_cost", "max_abs_control", "max_uncertainty_inf_norm")

#: smcjax.closedloop.implementation.VELOCITY_MODES and ANTI_WINDUP_MODES
VELOCITY_NAMES = ("measured", "difference")
ANTI_WINDUP_NAMES = ("none", "conditional")
#: smcjax.studies.sample_rate DEFAULT_FACTOR, DEFAULT_RTOL; draws of a sample-rate search with --spread only
SAMPLE_RATE_FACTOR = 2.0
SAMPLE_RATE_RTOL = 0.02
SAMPLE_RATE_DRAWS = 16

SYSTEM_HELP = (f"a paper system ({', '.join(PAPER_SYSTEMS)}), an MJCF file (.xml), package:path/model.xml, "
               "a study file (.toml) or package.module:attribute (docs: how-to/own-robot.md); "
               "'smcjax describe SYSTEM' lists its joints, parameters, task and default gains")
ACTUAL_HELP = ("actual-system parameter, repeatable: spherical m, g, cd; triple m1, m2, m3, g; an MJCF robot or "
               "study file mass:BODY, damping:JOINT, armature:JOINT, ... ('smcjax describe SYSTEM' lists them)")


#: what a negative *value* looks like (``-1e-4``, ``-.5``, ``-inf``, ``-1/2``), so that ``--dt -1e-4`` and
#: ``--shard -1/2`` reach the range checks (which name the option and the allowed range) instead of
#: argparse's "expected one argument"; argparse's own pattern misses exponents and fractions
NEGATIVE_VALUE = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?(/\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)


class Parser(argparse.ArgumentParser):
    """An :class:`argparse.ArgumentParser` that takes ``-1e-4`` or ``-1/2`` after an option as its value
    (no smcjax option looks like a negative number, so nothing is ambiguous)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = NEGATIVE_VALUE


class Lazy:
    """A command by module and function name, imported when it is called (``args.func(args)``)."""

    def __init__(self, module: str, function: str):
        self.module, self.function = module, function

    def __call__(self, args):
        return getattr(importlib.import_module(self.module), self.function)(args)

    def __repr__(self) -> str:
        return f"Lazy({self.module}:{self.function})"


def add_problem_options(p: argparse.ArgumentParser, *, with_controller: bool = True) -> None:
    """Options shared by every subcommand that simulates a system."""
    # resolved by resolve_run_settings (after float64 is on: MJX models take the width in force)
    p.add_argument("system", metavar="SYSTEM", help=SYSTEM_HELP)
    if with_controller:
        p.add_argument("--controller", choices=list(CONTROLLER_NAMES), metavar="NAME", default=None,
                       help=f"one of: {', '.join(CONTROLLER_NAMES)} (default: the system's)")
        p.add_argument("--gain", action="append", metavar="KEY=VALUE", default=[],
                       help="override a gain (b, k, eps, gamma, eta, mu_min, mu_max, lambda_max, "
                            "kp, ki, kd, ...); repeatable, each key once")
    p.add_argument("--actual", action="append", metavar="KEY=VALUE", default=[], help=ACTUAL_HELP)
    p.add_argument("--t1", type=float, default=None, help="final time in s (default: the system's)")
    p.add_argument("--dt", type=float, default=None,
                   help="fixed step in s; with --rtol/--atol the adaptive initial step instead "
                        "(default: the system's set-up, spherical 1e-4 fixed, triple and MJCF adaptive)")
    p.add_argument("--rtol", type=float, default=None,
                   help="adaptive relative tolerance (give --atol too)")
    p.add_argument("--atol", type=float, default=None,
                   help="adaptive absolute tolerance (give --rtol too)")
    p.add_argument("--solver", default="dopri5",
                   help=f"diffrax solver: {', '.join(SOLVER_NAMES)} (default dopri5)")
    p.add_argument("--force", action="store_true",
                   help="run even when the step-stability guard finds a fixed explicit step "
                        "outside the solver's stability region (smcjax.closedloop.stability)")


def add_implementation_options(p: argparse.ArgumentParser) -> None:
    """Add the digital-implementation options to ``p`` (one argument group)."""
    g = p.add_argument_group("digital implementation (sampled-data control, issue 21)")
    g.add_argument("--sample-period", type=float, default=None, metavar="TS",
                   help="sample the controller every TS s with a zero-order hold (default: continuous); "
                        "--dt is then the largest integration sub-step inside a period")
    g.add_argument("--delay", type=float, default=None, metavar="TAU",
                   help="computation delay in s: F_k acts from t_k + TAU (default 0; one sample = TS)")
    g.add_argument("--noise", action="append", default=[], metavar="KEY=SIGMA",
                   help="Gaussian measurement noise σ on the sampled actual state: KEY q, qd, q[i] or qd[i] "
                        "(coordinate units); repeatable")
    g.add_argument("--noise-seed", type=int, default=None, metavar="SEED",
                   help="seed of the measurement noise (default 0); with the draw and sample index it keys "
                        "a counter-based PRNG")
    g.add_argument("--velocity", choices=VELOCITY_NAMES, default=None,
                   help="measured q̇_c (default) or the backward difference of the measured positions")
    g.add_argument("--quantization", type=float, default=None, metavar="DELTA",
                   help="round the measured positions to multiples of DELTA (encoder resolution)")
    g.add_argument("--force-limit", default=None, metavar="F[,F,...]",
                   help="clip each coordinate of the force F_k to ±F (one value, or one per coordinate)")
    g.add_argument("--rate-limit", default=None, metavar="R[,R,...]",
                   help="bound |F_k - F_{k-1}| by R·TS (force units per s; one value or one per coordinate)")
    g.add_argument("--anti-windup", choices=ANTI_WINDUP_NAMES, default=None,
                   help="conditional: freeze the integral of a saturated coordinate while the error pushes "
                        "further into saturation (default none)")
    g.add_argument("--continuous", action="store_true",
                   help="the paper's continuous loop even when the study file has an [implementation] table "
                        "(refused together with --sample-period or another implementation option)")


def add_run(subparsers) -> None:
    """``smcjax run``: its parser and options."""
    p = subparsers.add_parser(
        "run", help="simulate one closed loop: any system (paper, MJCF, study file, module:attr), one controller",
        description="Simulate the nominal system's FECM reference motion (Eq. (13)) and the actual, uncertain "
                    "system under the reference force plus the controller's compensation (Eq. (16)) for SYSTEM: "
                    "a paper system, an MJCF file, a study file or package.module:attribute.  Prints the "
                    "tracking error, control effort and peak control per coordinate (with units), checks the "
                    "controller's design assumptions (Eqs. (21), (29), (41)) and, for MJCF robots, the "
                    "actuator limits of the model; exit status 1 when the run diverged.")
    add_problem_options(p)
    p.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="cap on the solver's steps (default: t1/dt for a fixed step, 1e7 adaptive); a run "
                        "that reaches it is reported as diverged (status max_steps_reached)")
    p.add_argument("--json", metavar="PATH", default=None, help="write the metrics as JSON (checked before the run)")
    add_implementation_options(p)
    p.set_defaults(func=Lazy("smcjax.cli.run", "run_command"))


def add_sweep(subparsers) -> None:
    p = subparsers.add_parser(
        "sweep", help="Monte-Carlo robustness sweep over uncertain actual parameters",
        description="Simulate N draws of the actual system's parameters around nominal with one "
                    "controller; chunked, sharded over all JAX devices, resumable.  Writes "
                    "results.npz, metadata.json and summary.json into --out.",
    )
    add_problem_options(p)
    p.add_argument("--draws", type=int, required=True, metavar="N", help="number of draws")
    p.add_argument("--spread", action="append", metavar="NAME=FRACTION", default=[],
                   help="relative spread of a parameter (uniform: half-width; normal: std, cut at "
                        "3 std); repeatable.  Default: spherical m=0.2 g=0.1 cd=0.25; triple "
                        "m1=m2=m3=0.1 g=0.05 (the paper's ±10 %% masses, ±5 %% g); an MJCF robot or study "
                        "file: its [spread] (default mass:*=0.2 damping:*=0.2; see smcjax describe SYSTEM).  "
                        "With a digital implementation also delay, force_limit, noise:q, noise:qd: a fraction "
                        "of the implementation's value or an interval LO:HI (e.g. delay=0:2e-3)")
    p.add_argument("--dist", choices=DISTRIBUTION_NAMES, default="uniform")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk", type=int, default=1000, metavar="K",
                   help="draws per compiled chunk (memory grows with K, not N; default 1000)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default sweep-SYSTEM-CONTROLLER)")
    p.add_argument("--resume", action="store_true", help="continue a sweep in --out")
    p.add_argument("--tol", action="append", metavar="METRIC=VALUE", default=[],
                   help="report the fraction of draws with max_i |METRIC_i| <= VALUE; repeatable")
    p.add_argument("--plot", action="store_true", help="write figures into DIR/figures")
    p.add_argument("--trajectories", type=int, default=None, metavar="N",
                   help="save e(t), u(t) of the first N draws (default 64 with --plot, else 0)")
    p.add_argument("--traj-points", type=int, default=201)
    p.add_argument("--max-steps", type=int, default=None, help="solver step cap per draw")
    p.add_argument("--method", default=None, help="simulate_batch method (when available)")
    p.add_argument("--backend", default=None, choices=("xla", "c"),
                   help="the fixed-step or adaptive kernel's loop: 'c' generated C compiled by the system's cc, "
                        "'xla' XLA's (default: C where it applies, i.e. a C compiler, at most 3 joints, and a "
                        "fixed step or an explicit adaptive pair; a Rosenbrock method from draws x t1 >= 50,000 "
                        "simulated seconds on, where its one-off build pays)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--cpu-devices", default="auto", metavar="N",
                   help="on a CPU-only machine, split the host into N JAX devices so the draws are "
                        "sharded over N cores ('auto' = all cores, the default; 1 = one device). "
                        "Results do not depend on N.  GPUs/TPUs are always all used.")
    c = p.add_argument_group("beyond one machine (docs: how-to/cluster.md)")
    c.add_argument("--shard", default=None, metavar="K/N",
                   help="compute only the chunks c = K (mod N) into the shared --out, on this process's "
                        "devices (one SLURM array task each); writes chunk files only: run "
                        "'smcjax merge DIR' when every shard has finished")
    c.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run every chunk as a task on the Dask cluster at ADDRESS (tcp://host:8786); "
                        "needs the dask extra: pip install 'smcjax[dask]'")
    c.add_argument("--dask-workers", type=int, default=None, metavar="N",
                   help="run the chunks on a local Dask cluster of N single-threaded worker processes")
    add_implementation_options(p)
    p.set_defaults(func=Lazy("smcjax.cli.sweep", "sweep_command"))


def add_merge(subparsers) -> None:
    p = subparsers.add_parser(
        "merge", help="assemble results.npz / summary.json of a sweep computed by --shard K/N processes",
        description="Verify every chunk file of the sweep in DIR (configuration hash, chunk index, "
                    "checksum, draws) and write results.npz, metadata.json and summary.json. Exits "
                    "with status 2, listing them, when chunks are missing or invalid.",
    )
    p.add_argument("dir", metavar="DIR", help="the --out folder the shards wrote into")
    p.add_argument("--tol", action="append", metavar="METRIC=VALUE", default=[],
                   help="report the fraction of draws with max_i |METRIC_i| <= VALUE; repeatable")
    p.add_argument("--plot", action="store_true", help="write figures into DIR/figures")
    p.set_defaults(func=Lazy("smcjax.cli.merge", "merge_command"))


def add_reproduce(subparsers) -> None:
    """``smcjax reproduce [--out DIR] [--quick]``."""
    p = subparsers.add_parser("reproduce", help="regenerate every figure of Sect. 4, Table 1 and "
                                                "REPORT.md with verdicts per claim")
    p.add_argument("--out", default="paper-reproduction", metavar="DIR",
                   help="output folder (default: paper-reproduction)")
    p.add_argument("--quick", action="store_true",
                   help="shorter horizons (spherical 3 s, triple 2 s): a few minutes on 2 cores")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG files")
    p.set_defaults(func=Lazy("smcjax.cli.reproduce", "reproduce_command"))


def add_tune(subparsers) -> None:
    """``smcjax tune SYSTEM [--controller NAME] [--draws N] [--steps K] [--optimizer adam --lr X]
    [--loss TERM[=W] ...] [--seed S] [--out DIR]``."""
    p = subparsers.add_parser(
        "tune", help="tune controller gains by gradients over uncertain draws (optax)",
        description="Tune B, K, eta, eps (Eqs. (23), (32), (37)) by jax.grad through the closed "
                    "loop over a batch of uncertain draws; compare with the paper's gains on "
                    "held-out draws.  --t1/--dt set the TRAINING horizon/step; held-out runs use "
                    "the paper's set-up unless --heldout-t1 is given.  --gain sets initial gains.")
    add_problem_options(p)
    p.add_argument("--draws", type=int, default=8, metavar="N", help="training draws (default 8)")
    p.add_argument("--steps", type=int, default=30, metavar="K", help="optimiser steps (default 30)")
    p.add_argument("--optimizer", default="adam", choices=["adam", "adamw", "sgd", "rmsprop"])
    p.add_argument("--lr", type=float, default=0.1, help="learning rate in θ = log-gain units")
    p.add_argument("--loss", action="append", metavar="TERM[=W]", default=[],
                   help=f"loss term and weight, repeatable or comma-separated; terms: "
                        f"{', '.join(LOSS_TERM_NAMES)} (default ise)")
    p.add_argument("--reduce", choices=["mean", "cvar"], default="mean",
                   help="reduction over draws (default mean)")
    p.add_argument("--cvar-alpha", type=float, default=0.75, help="CVaR level α (default 0.75)")
    p.add_argument("--effort-limit", default="1.0",
                   help="constraint ΔE <= LIMIT * ΔE(initial gains) (Eq. (58)); 'none' disables")
    p.add_argument("--tune", default=None, metavar="NAMES",
                   help="comma-separated gains to tune (default: b,k,eps,eta for the SMCs)")
    p.add_argument("--per-coordinate", default="", metavar="NAMES",
                   help="tune these of b,k entry by entry (diag of B, K); no --gain command then")
    p.add_argument("--max-s-gain", default=None,
                   help="cap c = Γ/(ε μ_m)+η (Eq. (38)) or λ_M Γ/ε+η (Eq. (47)); 'none' = no cap")
    p.add_argument("--method", default="auto", metavar="ENGINE",
                   help="training engine: auto (the fixed-step kernel for a fixed --dt; the adaptive kernel, "
                        "Rodas5P for a stiff loop, for --rtol/--atol), fixed-step, adaptive, diffrax "
                        "(jax.vmap(simulate), the old path) or a kernel method (rodas5p, dopri5, ...); "
                        "the choice and its reason go into tuning.json")
    p.add_argument("--gradients", default="auto", choices=["auto", "reverse", "forward"],
                   help="AD mode on the adaptive kernel (default auto: forward mode for few tuned gains)")
    p.add_argument("--checkpoints", type=int, default=None,
                   help="reverse mode's stored states (default: the engine's)")
    p.add_argument("--spread", action="append", metavar="NAME=FRACTION", default=[],
                   help="relative half-width of the uniform training (and held-out) draws of a parameter, "
                        "repeatable (default: the system's own spread, as smcjax sweep)")
    p.add_argument("--seed", type=int, default=0, help="training-draw seed")
    p.add_argument("--heldout-draws", type=int, default=16)
    p.add_argument("--heldout-seed", type=int, default=None, help="default SEED + 1000")
    p.add_argument("--heldout-t1", type=float, default=None, help="default: the paper's t1")
    p.add_argument("--no-overlap", action="store_true",
                   help="simulate the initial gains on the held-out draws after training instead of in a "
                        "second thread while training compiles (less peak memory; each compile timed alone)")
    p.add_argument("--robust", default="none", metavar="{none,worst-case}",
                   help="worst-case: min-max tuning against adversarial points of the draws' box (inner "
                        "worst-case search of max_t ||e||_inf per step), plus a fresh worst-case search "
                        "on the held-out set-up (default none)")
    p.add_argument("--inner-steps", default="3", metavar="S",
                   help="--robust worst-case: ascent steps of the inner search per outer step (default 3)")
    p.add_argument("--inner-starts", default="4", metavar="K",
                   help="--robust worst-case: adversarial points (default 4)")
    p.add_argument("--inner-corners", default="auto", metavar="{auto,none}",
                   help="--robust worst-case: seed the inner search with the box's worst corner each outer "
                        "step (auto: when 2^d <= 64; none: off)")
    p.add_argument("--out", default=None, metavar="DIR", help="default tune-SYSTEM-CONTROLLER")
    add_implementation_options(p)
    p.set_defaults(func=Lazy("smcjax.cli.tune", "tune_command"))


def add_worst_case(subparsers) -> None:
    """``smcjax worst-case``: its parser and options."""
    p = subparsers.add_parser(
        "worst-case", help="search the uncertainty box for the worst case (projected gradient ascent)",
        description="Multi-start projected gradient ascent (optax Adam) over the actual-parameter box of "
                    "--spread, maximising --metric; starts from the worst draws of a small sweep plus random "
                    "points, all starts in one batch; the 2^d corners are checked and the worst point is "
                    "re-simulated with a finer reference solver.  Writes worst_case.json and worst_case.png "
                    "into --out.  Exit status 1 when some simulated point of the box diverged.")
    add_problem_options(p)
    p.add_argument("--metric", required=True, metavar="NAME",
                   help=f"the metric to maximise: {', '.join(WORST_CASE_METRIC_NAMES)}")
    p.add_argument("--spread", action="append", metavar="NAME=FRACTION", default=[],
                   help="relative spread of a parameter, as smcjax sweep (default: the sweep's per system); "
                        "with a digital implementation also delay=LO:HI, force_limit=..., noise:q=... "
                        "(searched like the actual parameters)")
    p.add_argument("--dist", choices=DISTRIBUTION_NAMES, default="uniform",
                   help="uniform: the box is ±spread; normal: the ±3 std support")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial sweep and the random starts")
    p.add_argument("--draws", type=int, default=None, metavar="N",
                   help="draws of the initial sweep that seeds the starts (default 64; fewer when --budget "
                        "cannot hold them)")
    p.add_argument("--starts", type=int, default=None, metavar="K",
                   help="ascent starts, one batch (default 8; fewer when --budget cannot hold them)")
    p.add_argument("--sweep-starts", type=int, default=None, metavar="KS",
                   help="how many starts are the worst sweep draws (default K/2; the rest are random)")
    p.add_argument("--steps", type=int, default=10, metavar="S", help="ascent steps (default 10)")
    p.add_argument("--budget", type=int, default=None, metavar="SIMULATIONS",
                   help="at most this many simulations (one forward run of one draw = 1, one gradient = "
                        "smcjax.studies.worst_case_search.GRADIENT_COST); cuts --steps, and shrinks --starts and "
                        "--draws when they are not given and one ascent step would not fit")
    p.add_argument("--lr", type=float, default=0.3, help="Adam learning rate in box units z in [-1, 1]")
    p.add_argument("--corners", choices=["auto", "yes", "no"], default="auto",
                   help="simulate the 2^d corners too (auto: when 2^d <= 64)")
    p.add_argument("--no-verify", action="store_true", help="skip the reference re-simulation of the worst point")
    p.add_argument("--method", default="auto",
                   help="integration engine: auto (the fixed-step kernel for a fixed step, the adaptive kernel with "
                        "the sweep's method choice for tolerances), fixed-step, adaptive, diffrax, or an adaptive-"
                        "kernel method (rodas5p, dopri5, ...)")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="B",
                   help="fixed-step kernel: steps per gradient checkpoint (bounds reverse-mode memory)")
    p.add_argument("--max-steps", type=int, default=None, help="solver step cap per draw")
    p.add_argument("--traj-points", type=int, default=401, help="points of the worst trajectory e(t)")
    p.add_argument("--no-plot", action="store_true", help="do not write worst_case.png")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default worst-case-SYSTEM-CONTROLLER-METRIC)")
    add_implementation_options(p)
    p.set_defaults(func=Lazy("smcjax.cli.worst_case", "worst_case_command"))



def add_describe(subparsers) -> None:
    """``smcjax describe SYSTEM [--json PATH|-]``."""
    p = subparsers.add_parser(
        "describe", help="list a system's joints, uncertain parameters, task, default gains and engine",
        description="Load SYSTEM (a paper system, MJCF file, study file or module:attribute) and print its "
                    "joints (type, range, actuator, limits), its uncertain parameters with nominal values and "
                    "default spreads, the task, the default controller and gains with how they were derived, "
                    "and the integration engine the sweep's auto rule would pick.  Simulates nothing.")
    p.add_argument("system", metavar="SYSTEM", help=SYSTEM_HELP)
    p.add_argument("--json", metavar="PATH", default=None, nargs="?", const="-",
                   help="write the description as JSON to PATH ('-' or no PATH: to stdout)")
    p.set_defaults(func=Lazy("smcjax.cli.describe", "describe_command"))


def add_sample_rate(subparsers) -> None:
    """``smcjax sample-rate``: its parser and options."""
    p = subparsers.add_parser(
        "sample-rate", help="the largest sample period at which the controller still works (sampled-data control)",
        description="Bisection, batched over the draws, for the largest sample period Ts at which every draw "
                    "stays finite and within --factor of its continuous max|e| (zero-order hold; the other "
                    "implementation options apply at every tried Ts; --sample-period is the first Ts tried). "
                    "Without --spread/--draws: the paper's single actual draw (--actual). Writes "
                    "sample_rate.json and sample_rate.png into --out.")
    add_problem_options(p)
    p.add_argument("--spread", action="append", metavar="NAME=FRACTION", default=[],
                   help="relative spread of an actual parameter around the nominal value (default with --draws: "
                        "the system's default spread)")
    p.add_argument("--dist", choices=DISTRIBUTION_NAMES, default="uniform", help="distribution of the draws")
    p.add_argument("--draws", type=int, default=None, metavar="N",
                   help=f"number of draws (default {SAMPLE_RATE_DRAWS} with --spread, else the paper's one draw)")
    p.add_argument("--seed", type=int, default=0, help="seed of the draws (default 0)")
    p.add_argument("--factor", type=float, default=SAMPLE_RATE_FACTOR,
                   help=f"pass: max|e_i| <= FACTOR x the continuous max|e_i| (default {SAMPLE_RATE_FACTOR:g})")
    p.add_argument("--bisection-rtol", dest="bisection_rtol", type=float, default=SAMPLE_RATE_RTOL,
                   help=f"stop when the bracket is narrower than this relative width (default {SAMPLE_RATE_RTOL:g})")
    p.add_argument("--out", default=None, metavar="DIR", help="write sample_rate.json and sample_rate.png here")
    add_implementation_options(p)
    p.set_defaults(func=Lazy("smcjax.cli.sample_rate", "sample_rate_command"))


#: the subcommands, in the order of ``smcjax --help``
SUBCOMMANDS = (add_run, add_sweep, add_merge, add_reproduce, add_tune, add_worst_case, add_sample_rate, add_describe)


def build_parser() -> argparse.ArgumentParser:
    """The ``smcjax`` parser with one subparser per entry of :data:`SUBCOMMANDS` (imports no JAX)."""
    parser = Parser(
        prog="smcjax",
        description="FECM reference control + continuous sliding-mode compensators (Cho et al. 2018)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for add in SUBCOMMANDS:
        add(sub)
    return parser


__all__ = ["ACTUAL_HELP", "ANTI_WINDUP_NAMES", "CONTROLLER_NAMES", "DISTRIBUTION_NAMES", "LOSS_TERM_NAMES",
           "NEGATIVE_VALUE", "Lazy", "PAPER_SYSTEMS", "Parser",
           "SAMPLE_RATE_DRAWS", "SAMPLE_RATE_FACTOR", "SAMPLE_RATE_RTOL", "SOLVER_NAMES",
           "SUBCOMMANDS", "SYSTEM_HELP", "VELOCITY_NAMES", "WORST_CASE_METRIC_NAMES",
           "add_implementation_options", "add_problem_options", "add_sample_rate", "build_parser"]
