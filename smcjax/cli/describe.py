"""``smcjax describe SYSTEM [--json [PATH]]``: what smcjax knows of a system, without simulating it.

Joints (type, range, actuator, force limit), uncertain parameters (nominal value, the default actual
draw, the default spread), the task, the default controller and gains with how they were derived,
and the engine a default ``smcjax sweep`` would take (:func:`smcjax.batch.engine.select_engine`).
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any

import numpy as np

from smcjax._io import write_json
from smcjax.batch.engine import select_engine
from smcjax.cli.options import check_output_file
from smcjax.closedloop.settings import SolverSettings
from smcjax.control.controllers import make_controller
from smcjax.errors import ConfigError
from smcjax.studies.uncertainty import default_spread
from smcjax.systems import resolve_system

#: the paper's task per system (Sect. 4), for describe
PAPER_TASKS = {
    "spherical-pendulum": {"kind": "paper", "text": "Sect. 4.1, Eqs. (51a)-(51b): x² + y² = L²/4 and "
                                                     "z = -(√3/2) L (a horizontal circle), Cartesian (x, y, z)"},
    "triple-pendulum": {"kind": "paper", "text": "Sect. 4.2, Eqs. (62)-(64): the energy of mass m1 held at "
                                                  "E1 = 0 (E = E2 + E3, nonholonomic), angles (θ1, θ2, θ3)"},
}


def describe_command(args) -> int:
    """Print (or write as JSON) :func:`describe_system`'s description of ``args.system``."""
    if args.json not in (None, "-"):
        check_output_file(args.json, "--json")
    info = describe_system(args.system, progress=args.json != "-")
    if args.json == "-":
        print(json.dumps(info, indent=2, default=_plain))
        return 0
    print_description(info)
    if args.json:
        write_json(args.json, info)
        print(f"wrote {args.json}")
    return 0


def _plain(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return str(x)


def describe_system(spec: str, *, progress: bool = False) -> dict[str, Any]:
    """A JSON-ready description of the system ``spec`` names (see the module docstring)."""
    ex = resolve_system(spec)
    name = ex.default_controller
    gains_map = ex.gains
    derived = bool(getattr(gains_map, "is_derived", lambda _: False)(name))
    if derived and progress:
        print(f"deriving the default {name} gains along the nominal task (one compile) ...", file=sys.stderr,
              flush=True)
    t0 = time.perf_counter()
    gains = dict(gains_map.get(name, {}))
    design = gains_map.design(name) if derived else {}
    if derived and progress:
        print(f"  done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    return {
        "system": ex.name,
        "section": ex.section,
        "source": getattr(ex, "source", "") or ex.name,
        "description": getattr(ex, "description", ""),
        "coordinates": list(ex.coordinates),
        "unit": ex.unit,
        "joints": _joints(ex),
        "parameters": _parameters(ex),
        "task": dict(getattr(ex, "task", {}) or PAPER_TASKS.get(ex.name, {"kind": "unknown"})),
        "controller": {"default": name, "gains": gains, "source": ex.gains_source.get(name, ""),
                       "derivation": design, "others": sorted(k for k in gains_map if k not in (name, "none"))},
        "simulation": {"t1": ex.t1, "dt": ex.dt, "rtol": ex.rtol, "atol": ex.atol},
        "engine": _engine(ex, name, gains),
    }


def _joints(ex) -> list[dict[str, Any]]:
    system = getattr(ex, "system", None)
    if system is not None and hasattr(system, "joint_table"):
        return system.joint_table()
    unit = "rad" if ex.unit == "rad" else ex.unit
    return [{"name": c, "type": "coordinate", "unit": unit, "range": None,
             "actuators": [{"name": "ideal", "gear": 1.0, "ctrlrange": None, "forcerange": None}],
             "force_limit": None, "force_unit": ""} for c in ex.coordinates]


def _parameters(ex) -> list[dict[str, Any]]:
    try:
        spread = default_spread(ex)
    except ConfigError:
        spread = {}
    return [{"name": k, "nominal": float(v), "actual": float(ex.actual_params.get(k, v)),
             "spread": None if k not in spread else float(spread[k])} for k, v in ex.nominal_params.items()]


def _engine(ex, name: str, gains: dict) -> dict[str, Any]:
    """The engine a default ``smcjax sweep`` takes: :func:`smcjax.batch.engine.select_engine` on the
    system's set-up, its nominal problem and the default controller (the one rule), with its reason."""
    settings = SolverSettings.resolve(ex)
    engine, reason = select_engine(settings, ex.problem(), make_controller(name, gains))
    return {**engine.to_dict(), "reason": reason}


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def print_description(info: dict[str, Any]) -> None:
    """The description as text, one block per part."""
    print(f"{info['system']}  ({info['section']}; {info['source']})")
    if info["description"]:
        print(f"  {info['description']}")
    print(f"joints ({len(info['joints'])}):")
    for j in info["joints"]:
        acts = ", ".join(f"{a['name']} (gear {_fmt(a['gear'])}, ctrlrange {_fmt(a['ctrlrange'])}, forcerange "
                         f"{_fmt(a['forcerange'])})" for a in j["actuators"]) or "ideal motor"
        limit = "unlimited" if j["force_limit"] is None else f"{j['force_limit']:.4g} {j['force_unit']}"
        print(f"  {j['name']:<14} {j['type']:<10} range {_fmt(j['range'])} {j['unit']}  actuator: {acts};  "
              f"force limit {limit}")
    print("uncertain parameters (nominal, default actual draw, default spread):")
    for p in info["parameters"]:
        spread = "-" if p["spread"] is None else f"±{100 * p['spread']:.3g} %"
        print(f"  {p['name']:<22} {p['nominal']:<12.6g} {p['actual']:<12.6g} {spread}")
    print("task:")
    for k, v in info["task"].items():
        print(f"  {k}: {_fmt(v)}")
    c = info["controller"]
    print(f"controller: {c['default']}  gains {', '.join(f'{k}={_fmt(v)}' for k, v in c['gains'].items())}")
    print(f"  how: {c['source']}")
    for k, v in c["derivation"].items():
        if k != "worst_corner":
            print(f"  {k}: {_fmt(v)}")
    sim = info["simulation"]
    stepping = f"dt={sim['dt']:g} s fixed" if sim["rtol"] is None else f"rtol={sim['rtol']:g}, atol={sim['atol']:g}"
    print(f"simulation: t1={sim['t1']:g} s, {stepping}")
    e = info["engine"]
    print(f"engine (smcjax sweep, auto): {e['engine']} / {e['method']}: {e['reason']}")


__all__ = ["describe_command", "describe_system", "print_description"]
