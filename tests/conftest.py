"""Shared fixtures, and the tests the quick check (``pytest -m "not slow"``) leaves out."""

from pathlib import Path

import numpy as np
import pytest

from pipeline.shipped import shipped_path


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: every test is reproducible."""
    return np.random.default_rng(20041)


@pytest.fixture(scope="session")
def hdri_dir() -> Path:
    """Folder of the four CC0 HDR maps shipped with the package."""
    return shipped_path("hdri")


#: Tests marked ``slow`` here (README: a quick check beside the full suite), by file and
#: function (every parametrisation): those over about 3 s in a full run on the 2-core machine
#: (2026-12-22, 783 tests in 411 s under load 7; these 30 took 190 s of it). One list
#: instead of decorators in every file; a name that no longer exists is an error.
SLOW_TESTS = {
    "test_acceptance_site.py": ["test_night_frames_neither_spoil_nor_are_needed_for_the_offset"],
    "test_bad_captures.py": ["test_bad_captures_are_named_and_good_ones_kept",
                             "test_text_that_is_not_utf8_is_named_and_stops_nothing"],
    "test_bad_configs.py": ["test_ctrl_c_while_the_background_compile_starts_prints_no_traceback"],
    "test_interrupts.py": ["test_ctrl_c_at_each_stage_then_rerun_matches_uninterrupted"],
    "test_bad_inputs.py": ["test_a_hundred_bad_files_stop_nothing"],
    "test_bad_stores.py": ["test_a_store_changed_in_place_is_not_skipped_as_unchanged",
                           "test_tampered_store_is_refused_by_render"],
    "test_bench_pathtraced.py": ["test_smooth_rows_cover_every_group"],
    "test_capture_command.py": ["test_loop_runs_at_the_cadence_and_stops_cleanly_on_sigterm"],
    "test_cli_fit_render.py": ["test_fit_pairs_stems_and_matches_single_process",
                               "test_fit_resume_and_existing_output"],
    "test_demo_e2e.py": ["test_demo_runs_end_to_end_and_reruns_as_a_no_op"],
    "test_distributed.py": ["test_cluster_fit_has_the_bits_of_the_one_process_fit",
                            "test_fit_process_killed_then_resumed", "test_resume_fits_only_missing_tiles",
                            "test_smooth_fit_with_sharp_pixels_on_the_cluster_equals_one_process",
                            "test_spatial_correction_with_halo_equals_single_process",
                            "test_tiled_equals_single_process", "test_worker_killed_mid_fit"],
    "test_fit_correction.py": ["test_correction_never_increases_error"],
    "test_fitting.py": ["test_kernel_fit_from_the_stack_equals_the_in_memory_fit",
                        "test_smooth_fit_from_the_stack_equals_the_in_memory_fit"],
    "test_hdr.py": ["test_recovered_response_merges_up_to_one_scale"],
    "test_ingest.py": ["test_two_overlapping_ingest_processes_take_each_file_exactly_once",
                       "test_watch_stops_cleanly_on_sigterm"],
    "test_kill_resume.py": ["test_kill_during_the_fit_then_rerun_gives_the_same_field",
                            "test_kill_at_random_points_then_rerun_matches_uninterrupted"],
    "test_probe_scene.py": ["test_capture_path_holds_to_the_truth"],
    "test_smooth.py": ["test_recovers_the_exact_transport_scene_better_than_the_kernels"],
    "test_smooth_sharp.py": ["test_a_store_with_a_window_outside_the_map_is_refused",
                             "test_smooth_and_noisy_pixels_keep_the_cell_model",
                             "test_the_mirror_pixel_is_refined_and_relights_new_skies",
                             "test_tiled_fit_stores_the_same_sharp_pixels_and_old_stores_load"],
    "test_stale_outputs.py": ["test_an_export_whose_training_images_are_gone_still_writes_its_report"],
    "test_unwrap.py": ["test_fine_checkerboard_does_not_alias"],
}


@pytest.hookimpl(tryfirst=True)  # before -m deselects by marker
def pytest_collection_modifyitems(config, items) -> None:
    """Mark the tests of :data:`SLOW_TESTS` ``slow``; a listed name that its (collected) test
    module does not define is an error: renamed or removed, fix the list."""
    modules = {}
    for item in items:
        file = item.path.name
        modules.setdefault(file, item.module)
        if item.originalname in SLOW_TESTS.get(file, ()):
            item.add_marker(pytest.mark.slow)
    stale = [f"{file}::{name}" for file, module in modules.items()
             for name in SLOW_TESTS.get(file, ()) if not hasattr(module, name)]
    if stale:
        raise pytest.UsageError(f"tests/conftest.py SLOW_TESTS names tests that do not exist: {stale}")
