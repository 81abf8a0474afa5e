"""``smcjax sweep SYSTEM --draws N [--spread NAME=FRACTION ...] [--out DIR] [--resume] ...``."""

from __future__ import annotations

import contextlib
import os
import time

from smcjax.cli.options import add_problem_options, check_output_dir, parse_key_values, resolve_run_settings
from smcjax.errors import ConfigError
from smcjax.plots.sweep import save_sweep_figures
from smcjax.studies.sweep import print_summary, run_sweep, use_cpu_devices
from smcjax.studies.sweep.config import check_shard
from smcjax.studies.sweep.distributed import check_workers, dask_client, import_distributed
from smcjax.studies.sweep.store import chunk_ranges
from smcjax.studies.uncertainty import DISTRIBUTIONS


def add_cli(subparsers) -> None:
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
                        "m1=m2=m3=0.1 g=0.05 (the paper's ±10 %% masses, ±5 %% g)")
    p.add_argument("--dist", choices=DISTRIBUTIONS, default="uniform")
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
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--cpu-devices", default="auto", metavar="N",
                   help="on a CPU-only machine, split the host into N JAX devices so the draws are "
                        "sharded over N cores ('auto' = all cores, the default; 1 = one device). "
                        "Results do not depend on N.  GPUs/TPUs are always all used.")
    c = p.add_argument_group("beyond one machine (README: Sweeps on a cluster)")
    c.add_argument("--shard", default=None, metavar="K/N",
                   help="compute only the chunks c = K (mod N) into the shared --out, on this process's "
                        "devices (one SLURM array task each); writes chunk files only: run "
                        "'smcjax merge DIR' when every shard has finished")
    c.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run every chunk as a task on the Dask cluster at ADDRESS (tcp://host:8786); "
                        "needs the dask extra: pip install 'smcjax[dask]'")
    c.add_argument("--dask-workers", type=int, default=None, metavar="N",
                   help="run the chunks on a local Dask cluster of N single-threaded worker processes")
    p.set_defaults(func=sweep_command)


def check_engine_options(args) -> None:
    """Refuse combinations of --shard / --scheduler / --dask-workers / --plot / --tol before any compute."""
    shard = check_shard(args.shard)
    dask = args.scheduler is not None or args.dask_workers is not None
    if args.scheduler is not None and args.dask_workers is not None:
        raise ConfigError("give either --scheduler ADDRESS or --dask-workers N, not both")
    if shard is not None and dask:
        raise ConfigError("give either --shard K/N or a Dask cluster (--scheduler / --dask-workers), not both")
    if shard is not None and (args.plot or args.tol):
        raise ConfigError("a --shard writes chunk files only: give --plot / --tol to 'smcjax merge DIR'")
    if args.dask_workers is not None:
        check_workers(args.dask_workers)
    if dask:
        import_distributed()


def print_shard(r, out: str) -> None:
    info = r.metadata["shard"]
    t = r.metadata["timing"]
    print(f"shard {info['index']}/{info['count']} of {out}: chunk(s) {chunk_ranges(info['chunks']) or 'none'} "
          f"({t['chunks_computed']} computed, {r.metadata['resume']['chunks_reused']} reused, "
          f"compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s)"
          + ("" if info["complete"] else "; this shard is not finished"))
    print(f"a shard writes no results.npz / summary.json: when every shard has finished, run "
          f"'smcjax merge {out}'")


def sweep_command(args) -> int:
    """``smcjax sweep``: run (or resume) a sweep, print its summary, optionally draw figures."""
    if "XLA_FLAGS" not in os.environ or "device_count" not in os.environ["XLA_FLAGS"]:
        use_cpu_devices(args.cpu_devices)
    s = resolve_run_settings(args)  # the same controller / gains / step rules as smcjax run
    ex, name = s["example"], s["controller_name"]
    spread = parse_key_values(args.spread, "--spread") or None
    tol = parse_key_values(args.tol, "--tol")
    fixed = parse_key_values(args.actual, "--actual")
    out = args.out or f"sweep-{ex.name}-{name}"
    check_output_dir(out, "--out")
    n_traj = args.trajectories if args.trajectories is not None else (64 if args.plot else 0)
    check_engine_options(args)
    dask = args.scheduler is not None or args.dask_workers is not None
    t0 = time.perf_counter()
    with dask_client(args.scheduler, args.dask_workers) if dask else contextlib.nullcontext() as client:
        r = run_sweep(
            ex, name, s["gains"], draws=args.draws, spread=spread, dist=args.dist, seed=args.seed,
            fixed=fixed, chunk=args.chunk, settings=s["settings"], method=args.method,
            trajectories=n_traj, traj_points=args.traj_points, tolerances=tol, out=out,
            resume=args.resume, progress=not args.no_progress, shard=args.shard, client=client,
        )
    wall = time.perf_counter() - t0
    if args.shard is not None:
        print_shard(r, out)
        return 0
    print_summary(r.summary, wall)
    if args.plot:
        for path in save_sweep_figures(r, os.path.join(out, "figures")):
            print(f"wrote {path}")
    print(f"wrote {out}/results.npz, metadata.json, summary.json")
    return 0
