"""Test configuration: float64, a persistent compilation cache, shared compiled runs."""

import os

import jax

jax.config.update("jax_enable_x64", True)
_cache = os.environ.get("SMCJAX_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
# the CLI (smcjax.cli.main) turns the persistent cache on too: point it at the same folder
os.environ.setdefault("SMCJAX_CACHE_DIR", os.path.abspath(_cache))


# The quick tier (the README's test command, `-m "not slow"`) leaves out these long checks too; they run with
# `python -m pytest -m slow`.  Chosen from `--durations=0` of the whole quick tier (2026-12-21, 2 shared cores
# under load ~8-10: 5,786 s wall, 11,247 worker-s): each took >= 85 s there, and every one has a cheaper sibling
# that stays quick (the two-link arm's MuJoCo match for the other models, grad vs finite differences on
# diag-smc for pid, notebook 01 for 02-04, ...).  Tests using test_reproduce's `out`/`results` fixture (the paper
# reproduction at small size: 1,121 s of set-up) are slow as well.
QUICK_TIER_EXCLUDED = frozenset({
    "tests/test_reliability.py::test_property_every_gain_and_parameter",
    "tests/test_reliability.py::test_property_time_and_solver_options",
    "tests/test_reliability.py::test_a_nan_draw_gets_status_diverged_through_simulate",
    "tests/test_mjcf.py::test_jaco_one_step_closed_loop_signals_are_finite",
    "tests/test_mjcf.py::test_mass_matrix_and_forces_match_mujoco_c[gymnasium-pusher-mjx]",
    "tests/test_mjcf.py::test_mass_matrix_and_forces_match_mujoco_c[gymnasium-pusher-tree]",
    "tests/test_mjcf.py::test_mass_matrix_and_forces_match_mujoco_c[kinova-jaco-mjx]",
    "tests/test_mjcf.py::test_mass_matrix_and_forces_match_mujoco_c[kinova-jaco-tree]",
    "tests/test_mjcf.py::test_mass_matrix_and_forces_match_mujoco_c[gymnasium-reacher-mjx]",
    "tests/test_mjcf.py::test_tree_gradient_with_respect_to_a_mass",
    "tests/test_loader.py::test_module_attribute_spec_round_trips_to_a_runnable_example",
    "tests/test_sweep.py::test_two_devices_equal_one",
    "tests/test_simulate.py::test_grad_of_metric_matches_finite_differences[pid-kd--45.0]",
    "tests/test_simulate.py::test_grad_wrt_actual_parameter",
    "tests/test_simulate.py::test_implicit_solver_runs_through_the_monitor_wrapper",
    "tests/test_compile_scaling.py::test_vector_lowering_gives_the_plain_right_hand_side_and_jacobian",
    "tests/test_sampled.py::test_grad_matches_finite_differences_for_a_gain",
    "tests/test_sampled.py::test_batched_fractional_delay_matches_single_runs",
    "tests/test_sampled.py::test_noise_per_draw_results_do_not_depend_on_batch_composition",
    "tests/test_notebooks.py::test_notebook_executes[02_your_own_system.ipynb]",
    "tests/test_notebooks.py::test_notebook_executes[03_monte_carlo.ipynb]",
    "tests/test_notebooks.py::test_notebook_executes[04_gain_tuning.ipynb]",
    "tests/test_adaptive.py::test_rodas5p_matches_a_converged_fixed_step_reference",
    "tests/test_fast.py::test_checkpointed_reverse_mode_equals_plain",
    "tests/test_fast.py::test_triple_pendulum_matrix_smc_matches_diffrax",
    "tests/test_simd.py::test_fast_kernel_lower_linalg_gives_the_same_metrics[spherical-pendulum-diag-smc-0.05-0.0001]",
    "tests/test_tune.py::test_fixed_step_training_runs_on_the_kernel_and_matches_the_diffrax_gradient",
    "tests/test_engine.py::test_engine_form_equals_keyword_form",
    "tests/test_study_tasks.py::test_run_reports_units_and_warns_when_the_force_exceeds_the_model",
    "tests/test_sweep_resume.py::test_kill_9_then_resume_is_bitwise_identical",
    "tests/test_shards.py::test_shard_zero_writes_the_trajectories_and_merge_checks_them",
    "tests/test_benchmarks.py::test_numba_peer_matches_smcjax",
})
_REPRODUCTION_FIXTURES = frozenset({"out", "results"})


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        reproduction = item.nodeid.startswith("tests/test_reproduce.py") and bool(
            _REPRODUCTION_FIXTURES & set(getattr(item, "fixturenames", ())))
        if item.nodeid in QUICK_TIER_EXCLUDED or reproduction:
            item.add_marker(pytest.mark.slow)
