"""Benchmark: issue 20's whole-process targets, each command as a new user types it, one at a time.

Each row runs one ``smcjax`` command in a fresh process under ``/usr/bin/time -v`` with an empty
compile cache (``SMCJAX_CACHE_DIR=off``; the ``sweep-repeat`` row uses a private warm cache, as a
user's second sweep would) and reports the wall time, CPU time (user + sys), peak RSS and the
figures the command prints or writes (compile and run seconds), against the issue's target.

Absolute times depend on the machine (they differed ~1.7× between two sessions' 2-core machines
for the same code): compare two machines by a row both ran (the triple pendulum's tune is the
shortest whole-program one), and record the load (``os.getloadavg``) before and after.

    python benchmarks/issue20_targets.py --json benchmarks/issue20_targets.json
    python benchmarks/issue20_targets.py --only help import arm-tune
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
ARM4 = os.path.join(ROOT, "tests", "models", "arm4.toml")
JACO = os.path.join(ROOT, "smcjax", "systems", "models", "jaco_circle.toml")

IMPORT = ("import time; t = time.perf_counter(); import jax, diffrax; a = time.perf_counter(); "
          "import smcjax; smcjax.simulate; b = time.perf_counter(); "
          "print(f'jax+diffrax {a - t:.3f} s; smcjax beyond them {b - a:.3f} s')")
LOAD = ("import time, smcjax; from smcjax.systems import resolve_system; t = time.perf_counter(); "
        f"ex = resolve_system({ARM4!r}); ex.problem(); ex.gains; "
        "print(f'study file loaded in {time.perf_counter() - t:.3f} s')")

#: name -> (argv with {out} for a fresh output folder, target text, seconds limit on `measure`, measure)
ROWS = {
    "help": (["smcjax", "--help"], "smcjax --help <= 1 s", 1.0, "wall_s"),
    "import": ([sys.executable, "-c", IMPORT], "import smcjax <= jax + diffrax + 0.3 s", 0.3, "beyond"),
    "load": ([sys.executable, "-c", LOAD], "a study file loads in <= 5 s", 5.0, "loaded"),
    "sweep-repeat": (["smcjax", "sweep", "spherical-pendulum", "--draws", "16", "--t1", "0.5", "--out", "{out}"],
                     "a repeated small sweep: <= 3 s beyond import + compile + run", 3.0, "overhead"),
    "arm-sweep": (["smcjax", "sweep", ARM4, "--draws", "64", "--t1", "0.5", "--out", "{out}"],
                  "arm default sweep (64 draws x 0.5 s) <= 2 min whole process", 120.0, "wall_s"),
    "jaco-sweep": (["smcjax", "sweep", JACO, "--draws", "1000", "--out", "{out}"],
                   "Jaco 1,000 x 2 s default sweep <= 5 min, compile <= 60 s", 60.0, "compile_s"),
    "arm-tune": (["smcjax", "tune", ARM4, "--draws", "2", "--steps", "3", "--t1", "0.1", "--out", "{out}"],
                 "arm tune (3 steps) <= 2 min whole process", 120.0, "wall_s"),
    "triple-tune": (["smcjax", "tune", "triple-pendulum", "--steps", "2", "--draws", "2", "--heldout-draws", "1",
                     "--heldout-t1", "0.01", "--no-overlap", "--out", "{out}"],
                    "triple pendulum tune: training compile <= 30 s", 30.0, "compile_s"),
    "arm-worst-case": (["smcjax", "worst-case", ARM4, "--metric", "max_abs_error", "--budget", "40",
                        "--out", "{out}", "--force"],
                       "arm worst-case --budget 40 <= 3 min whole process", 180.0, "wall_s"),
}


def _time_v(text: str) -> dict:
    def field(label):
        m = re.search(rf"{re.escape(label)}: (.+)", text)
        return m.group(1).strip() if m else None

    wall = field("Elapsed (wall clock) time (h:mm:ss or m:ss)")
    parts = [float(p) for p in wall.split(":")] if wall else []
    seconds = sum(p * 60 ** k for k, p in enumerate(reversed(parts))) if parts else None
    return {"wall_s": seconds, "cpu_s": float(field("User time (seconds)")) + float(field("System time (seconds)")),
            "peak_rss_mb": int(field("Maximum resident set size (kbytes)")) / 1024}


def _timing(out: str) -> dict:
    path = os.path.join(out, "metadata.json")
    if not os.path.exists(path):
        return {}
    t = json.load(open(path)).get("timing", {})
    return {k: t[k] for k in ("compile_s", "run_s") if k in t}


def run_row(name: str, workdir: str) -> dict:
    argv, target, limit, measure = ROWS[name]
    out = os.path.join(workdir, name)
    env = {**os.environ, "SMCJAX_CACHE_DIR": "off"}
    if name == "sweep-repeat":  # the first sweep fills a private cache; the second is measured
        env["SMCJAX_CACHE_DIR"] = os.path.join(workdir, "cache")
        subprocess.run([a.replace("{out}", out + "-first") for a in argv], env=env, capture_output=True, check=True)
    cmd = ["/usr/bin/time", "-v", *[a.replace("{out}", out) for a in argv]]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=workdir)
    text = p.stdout + p.stderr
    row = {"row": name, "command": " ".join(argv).replace("{out}", "OUT"), "target": target, "exit": p.returncode,
           **_time_v(p.stderr), **_timing(out)}
    compiles = [float(x) for x in re.findall(r"compiled the training step .*? in ([0-9.]+) s", text)]
    if compiles:
        row["compile_s"] = compiles[0]
    for key, pattern in (("beyond", r"beyond them ([0-9.]+) s"), ("loaded", r"loaded in ([0-9.]+) s")):
        m = re.search(pattern, text)
        if m:
            row[key] = float(m.group(1))
    if name == "sweep-repeat":  # whole process minus the import and the sweep's own compile + run
        imp = subprocess.run([sys.executable, "-c", IMPORT], capture_output=True, text=True, env=env).stdout
        jax_s, beyond = (float(x) for x in re.findall(r"([0-9.]+) s", imp))
        row["overhead"] = row["wall_s"] - (jax_s + beyond) - row.get("compile_s", 0.0) - row.get("run_s", 0.0)
    value = row.get(measure)
    row["value"], row["limit"] = value, limit
    row["met"] = p.returncode == 0 and value is not None and value <= limit
    if p.returncode != 0:
        row["tail"] = text[-2000:]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=list(ROWS), help="rows to run (default: all)")
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args(argv)
    workdir = tempfile.mkdtemp(prefix="issue20-")
    rows, load_before = [], os.getloadavg()
    try:
        for name in args.only or list(ROWS):
            t0 = time.perf_counter()
            row = run_row(name, workdir)
            rows.append(row)
            value = None if row["value"] is None else round(row["value"], 3)
            print(f"{name:15s} {'met ' if row['met'] else 'MISS'} {value!s:>9} (limit {row['limit']:g}; "
                  f"wall {row['wall_s']:.1f} s, CPU {row['cpu_s']:.1f} s, {row['peak_rss_mb']:.0f} MB"
                  + (f", compile {row['compile_s']:.1f} s" if "compile_s" in row else "")
                  + (f", run {row['run_s']:.1f} s" if "run_s" in row else "")
                  + f")  [{time.perf_counter() - t0:.0f} s]  {row['target']}", flush=True)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"load_before": load_before, "load_after": os.getloadavg(), "cpus": os.cpu_count(),
                       "rows": rows}, f, indent=1)
    return 0 if all(r["met"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
