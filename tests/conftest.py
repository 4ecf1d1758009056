"""Test settings: XLA's quicker-compiling CPU code generator; strict dtype and rank
promotion; JAX's persistent compilation cache in a temporary directory for the session
(so subprocesses and notebook kernels reuse programs); the session's shared scene,
target and fit (each program compiled once)."""

import os
import shutil
import subprocess
import sys
import tempfile

# XLA's older CPU fusion code generator compiles the suite's programs faster (the same
# programs, other machine code: docs/testing.md); JAXVPT_TEST_CODEGEN=default keeps XLA's
# defaults.  Decided once, by the process that starts the session (the workers inherit it).
_QUICK = "--xla_cpu_use_fusion_emitters=false"
if "JAXVPT_TEST_CODEGEN" not in os.environ:
    _flags = f"{os.environ.get('XLA_FLAGS', '')} {_QUICK}".strip()
    _known = subprocess.run([sys.executable, "-c", "import jax; jax.devices()"], capture_output=True,
                            env=os.environ | {"XLA_FLAGS": _flags, "JAX_PLATFORMS": "cpu"}).returncode == 0
    os.environ["JAXVPT_TEST_CODEGEN"] = "quick" if _known else "default"  # (an XLA without the flag)
    if _known:
        os.environ["XLA_FLAGS"] = _flags

# never the user's cache; xdist's workers inherit the controller's directory
_OWN_CACHE = None
if "JAXVPT_TEST_CACHE_DIR" not in os.environ:
    _OWN_CACHE = os.environ["JAXVPT_TEST_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxvpt-test-cache-")
os.environ["JAXVPT_CACHE_DIR"] = os.environ["JAXVPT_TEST_CACHE_DIR"]

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from helpers import DENSE4, FIT_CONFIG, FIT_SIZE, load  # noqa: E402

import jaxvpt  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
jaxvpt.enable_compilation_cache()  # the directory above


# the tests that take longest (10 s or more each on 2 cores, mostly compiling): `pytest -m "not slow"`
# leaves them out (docs/testing.md); CI and the README's command run everything
SLOW = {
    "test_allocated.py": {
        "test_allocated_render_is_unbiased_per_pixel",
        "test_uniform_table_reproduces_render",
    },
    "test_aot.py": {
        "test_stored_executable_loads_in_a_later_process",
    },
    "test_chromatic.py": {
        "test_coloured_forward_scattering_fog_under_an_exposure_differentiates_as_ad",
        "test_each_channel_renders_as_the_grey_medium_of_its_coefficients",
        "test_one_pass_derivatives_are_ad_per_channel",
    },
    "test_derivatives.py": {
        "test_batched_walk_takes_the_narrowing_scans_paths",
        "test_compacting_walk_takes_the_scans_paths",
        "test_derivatives_are_forward_mode_ad_with_the_same_key",
        "test_derivatives_with_a_frozen_mixture_proposal_and_groups",
        "test_g_derivative_is_forward_mode_ad_with_the_same_key",
        "test_paths_spread_over_two_devices_give_the_one_device_image",
        "test_thinned_images_do_not_depend_on_the_chunk_size",
    },
    "test_distributed.py": {
        "test_a_process_that_dies_stops_the_others_with_a_clear_error",
        "test_two_devices_in_one_process_give_the_one_device_image",
        "test_two_processes_fit_as_one",
        "test_two_processes_give_the_one_process_image",
    },
    "test_docs.py": {
        "test_readme_shell_and_python_run",
    },
    "test_experiments.py": {
        "test_accuracy_vs_time_smoke",
        "test_notebook_runs_at_a_tiny_size",
        "test_real_fog_study_runs_at_a_tiny_size",
        "test_recovery_and_bias_studies_run_at_a_tiny_size",
    },
    "test_tracking.py": {
        "test_hard_grids_stay_finite",
    },
    "test_density_fit.py": {
        "test_a_views_gradient_is_the_second_renders_pullback_weighted_by_the_first",
        "test_an_interrupted_fit_returns_its_last_grid",
        "test_bad_input_gets_named_errors",
        "test_the_command_line_recovers_a_constant_density_and_writes_grid_and_history",
        "test_the_albedo_and_g_are_fitted_with_the_density",
        "test_the_mean_gradient_is_zero_at_the_truth",
    },
    "test_grid_medium.py": {
        "test_a_constant_coloured_grid_renders_the_homogeneous_image",
        "test_a_constant_grid_renders_the_homogeneous_image",
        "test_forward_mode_derivatives_match_the_homogeneous_ones",
        "test_hard_grids_render_finite",
        "test_reverse_mode_is_forward_mode_through_the_render",
        "test_single_scattering_in_a_graded_grid_matches_quadrature",
    },
    "test_height_fog.py": {
        "test_coloured_height_fog_with_a_channel_without_fog_is_finite",
        "test_height_fog_is_finite_in_hard_cases",
        "test_one_pass_derivatives_are_forward_mode_ad_in_height_fog",
        "test_scale_height_gradient_matches_finite_differences_of_the_mean_image",
    },
    "test_fit.py": {
        "test_homogeneous_fog_is_fitted_as_height_fog_from_a_start_scale_height",
        "test_a_step_too_noisy_at_the_most_pairs_is_reported",
        "test_adam_baseline_runs_and_reports",
        "test_fixed_key_baselines_decrease_their_objective",
        "test_one_program_least_squares_is_the_same_fit",
    },
    "test_fit_params.py": {
        "test_fit_recovers_g",
    },
    "test_gradients.py": {
        "test_checkpoint_gives_the_same_gradient",
        "test_freeflight_gradient_matches_seed_gradient",
        "test_g_gradient_matches_fd_of_mean_image",
        "test_grad_jacfwd_jvp_agree",
        "test_gradients_finite_in_hard_cases",
        "test_other_estimators_gradient_matches_freeflight",
        "test_same_key_finite_differences_x64",
    },
    "test_hard_cases.py": {
        "test_depth_extremes",
        "test_nearly_degenerate_phase_functions",
        "test_one_sample_and_one_pixel",
        "test_sigma_extremes",
    },
    "test_medium.py": {
        "test_the_walk_knows_a_medium_only_by_its_interface",
    },
    "test_package.py": {
        "test_the_installed_wheel_renders_a_bundled_scene_from_another_directory",
    },
    "test_solver.py": {
        "test_noisy_steps_are_damped_and_the_estimate_stays_calibrated",
        "test_presearch_goes_on_from_the_best_candidate",
    },
    "test_transport.py": {
        "test_estimators_agree_with_freeflight",
        "test_estimators_agree_with_freeflight_under_hg",
        "test_furnace_non_absorbing_fog",
        "test_same_key_same_bits_and_chunking_invariance",
        "test_vanishing_fog_equals_no_fog",
    },
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.originalname in SLOW.get(item.path.name, ()):
            item.add_marker(pytest.mark.slow)


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the process that made it removes it
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


@pytest.fixture(autouse=True)
def _strict_dtypes():
    with jax.numpy_dtype_promotion("strict"):
        yield


@pytest.fixture(scope="session")
def scene():
    """cornell_fog at the fit tests' size."""
    return load("cornell_fog", width=FIT_SIZE, height=FIT_SIZE)


@pytest.fixture(scope="session")
def target(scene):
    """A 512-spp render of cornell_fog's truth at the fit tests' depth (key 99)."""
    return np.asarray(jaxvpt.render(scene, key=jax.random.key(99), spp=512, max_depth=FIT_CONFIG.max_depth))


@pytest.fixture(scope="session")
def fitted(scene, target):
    """The default solver from a start 4x too dense (both coefficients), key 1."""
    return jaxvpt.fit(scene, target, init=DENSE4, config=FIT_CONFIG,
                      key=jax.random.key(1), max_steps=64)
