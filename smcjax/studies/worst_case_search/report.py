"""Printing a worst-case report (``worst_case.json``)."""

from __future__ import annotations

from collections.abc import Mapping


def print_worst_case(report: Mapping) -> None:
    """Print the worst point, its reference check, the sweep's and the corners' worst, and the cost."""
    w, m = report["worst"], report["metric"]["name"]
    sims = report["simulations"]
    params = ", ".join(f"{k}={v:.6g}" for k, v in w["params"].items())
    print(f"{report['system']} / {report['controller']}: worst {m} = {w['value']:.6g} at {params} "
          f"({w['location']}; found by the {w['source']})")
    e = report.get("engine")
    if e:
        print(f"  integration: {e['engine']} ({e['method']}), gradients in {e['gradients']} mode")
    ref = report.get("reference")
    if ref:
        print(f"  reference re-simulation ({ref['describe']}): {ref['value']:.6g} "
              f"(relative difference {ref['relative_difference']:+.2e}, status {ref['status']})")
    if report.get("ascent_best"):
        print(f"  best ascent iterate {report['ascent_best']['value']:.6g}")
    sw = report["sweep"].get("worst")
    if sw:
        print(f"  worst of the {report['sweep']['draws']}-draw sweep {sw['value']:.6g}")
    c = report.get("corners")
    if c and "worst_value" in c:
        print(f"  worst of the {c['count']} corners {c['worst_value']:.6g}; the worst point is "
              f"{'on a corner' if c['worst_is_on_a_corner'] else 'not on a corner'}")
    g = report.get("gamma")
    if g and "worst_over_gamma" in g:
        print(f"  Gamma = {g['gamma']:g}: worst / Gamma = {g['worst_over_gamma']:.4f} "
              f"(Eq. (21) {'holds' if g['eq21_holds_at_worst'] else 'VIOLATED'} at the worst point)")
    if report["diverged_points"]:
        print(f"  the closed loop DIVERGED at {len(report['diverged_points'])} simulated point(s), first at "
              f"{report['diverged_points'][0]['params']}")
    print(f"  simulations: {sims['total']} (sweep {sims['sweep']}, ascent {sims['ascent']} = "
          f"{sims['ascent_gradient_evaluations']} gradient evaluations x {sims['gradient_cost']}, final "
          f"{sims['final_iterates']}, corners {sims['corners']})"
          + (f" of a budget of {sims['budget']}" if sims["budget"] else ""))
    if sims.get("measured_equivalent") is not None:
        print(f"  with this run's measured gradient/forward time ratio "
              f"{report['timing']['measured_gradient_cost']:.1f}: {sims['measured_equivalent']:.0f} simulations")


__all__ = ["print_worst_case"]
