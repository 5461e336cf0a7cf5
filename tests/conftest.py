"""Shared fixtures, the session's thread policy and the unit / e2e split of the suite.

Threads: one fixed torch thread count for the whole session, in this process and in the `python -m aonet`
subprocesses the tests start (AONET_THREADS, inherited): min(2, CPUs) unless the caller set AONET_THREADS. Fixed,
because exact comparisons between runs must not depend on the machine's load (aonet.threads would otherwise adapt
it); at most 2, because the tiny test models gain nothing from more. Every test starts with that count and leaves
with it (`_session_threads`), whatever it or a CLI call with --threads changed; `one_thread` gives a test one.
Test modules set no thread counts of their own.

Markers: every test is exactly one of `unit` (a function or class on small inputs, in this process) or `e2e` (an
end-to-end run: quickstart, the experiment grid, a Gradio server, DDP, kill-and-resume, a pipeline or training run
judged by its outcome, anything that starts `python` processes); `E2E` below lists the e2e tests, every other test
is marked unit. `slow` (excluded by default) and
`gpu` are set on the tests themselves. `make test-unit` runs `-m "unit and not slow and not gpu"`.
"""

import os  # isort: skip

_CPUS = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
os.environ.setdefault("AONET_THREADS", str(min(2, _CPUS)))
import aonet  # noqa: E402, F401  # isort: skip  (before torch: sets the OpenMP wait policy, see aonet.threads)
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

_THREADS = os.environ["AONET_THREADS"].strip()
SESSION_THREADS: int | None = int(_THREADS) if _THREADS.isdigit() and int(_THREADS) >= 1 else None
"""The session's torch thread count (None: AONET_THREADS=auto/off was asked for, torch is left to aonet's policy)."""


@pytest.fixture(autouse=True)
def _session_threads():
    """Each test starts with SESSION_THREADS torch threads and leaves them so (no count leaks into later tests)."""
    if SESSION_THREADS is None:
        yield
        return
    torch.set_num_threads(SESSION_THREADS)
    yield
    torch.set_num_threads(SESSION_THREADS)


@pytest.fixture
def one_thread():
    """One torch thread: bit-exact comparisons need the same reduction order in every process, and on a shared
    2-core machine more threads than free cores makes oneDNN/OpenMP many times slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ------------------------------------------------------------------------------------------------ synthetic data


@pytest.fixture(scope="session")
def synthetic_data(tmp_path_factory) -> Callable[..., Path]:
    """`build(categories, shapes_per_category, **settings)` -> the root of a synthetic dataset (`build_synthetic`
    with progress off), built once per session for each argument set and shared by every test that asks for the
    same one. Read-only: a test that damages files works on a copy (`shutil.copytree`)."""
    from aonet.data import BuildSettings, build_synthetic

    built: dict[tuple, Path] = {}

    def build(categories: list[str], shapes_per_category: int, **settings) -> Path:
        key = (tuple(categories), shapes_per_category, tuple(sorted(settings.items())))
        if key not in built:
            root = tmp_path_factory.mktemp("synthetic")
            build_synthetic(
                root, list(categories), shapes_per_category, BuildSettings(**settings), progress=False
            )
            built[key] = root
        return built[key]

    return build


@pytest.fixture(scope="session")
def tiny_data(synthetic_data) -> Path:
    """2 categories x 4 synthetic shapes (2 train / 1 val / 1 test each), 4 views of 64 px, 5k points: the training
    tests' set."""
    return synthetic_data(["chair", "table"], 4, n_views=4, img_size=64, n_points=5000, n_surface=2000)


# ------------------------------------------------------------------------------------------------ unit / e2e

E2E: dict[str, set[str] | None] = {
    "test_quickstart": None,  # the quickstart pipeline
    "test_experiment": None,  # the experiment grid
    "test_variant": None,  # train -> generate -> evaluate of one variant
    "test_demo": {  # a Gradio server, driven through gradio_client or a browser
        "test_reconstruct_endpoint_returns_meshes",
        "test_errors_are_reported_and_the_app_keeps_serving",
        "test_user_study_one_vote_per_pair",
        "test_browser_screenshot",
        "test_waves_of_requests_keep_disk_and_memory_bounded",
        "test_compile_warms_up_before_serving",
    },
    "test_train": {  # training runs judged by their outcome, kill-and-resume, DDP
        "test_loss_falls_val_iou_rises_and_best_checkpoint_is_best",
        "test_select_on_loss_keeps_lowest_val_loss",
        "test_sigkill_and_resume_ends_bit_identical",
        "test_sigterm_and_sigusr1_save_latest_exit_with_their_codes_and_resume_bit_identical",
        "test_ddp_two_gloo_processes_follow_the_single_process_curve",
        "test_ddp_sigterm_to_one_rank_stops_every_rank_at_the_same_step",
        "test_result_does_not_depend_on_the_number_of_workers",
        "test_torch_compile_matches_eager",
        "test_schedule_and_clipping_are_recorded_resume_bit_exactly_and_clipping_changes_the_run",
        "test_resume_extends_a_finished_run_and_checks_the_config",
    },
    "test_evaluate": {  # train / generate / eval pipelines
        "test_generate_and_eval_untrained_end_to_end",
        "test_generate_and_eval_briefly_trained",
    },
    "test_scaleout": {  # a local Ray cluster
        "test_ray_build_data_is_byte_identical_to_local",
        "test_ray_generate_equals_local",
        "test_ray_eval_equals_local",
        "test_ray_eval_worker_killed_mid_task_is_retried_and_equal",
    },
    "test_router": {  # router training runs
        "test_train_router_cli_reports_per_category_accuracy",
        "test_router_learns_synthetic_categories",
    },
    "test_bad_inputs": {  # the demo's server, in this process and as `python -m aonet demo`
        "test_demo_busy_port_and_failed_starts_leave_nothing",
        "test_demo_removes_its_folder_on_sigterm",
    },
    "test_bad_inputs_eval": {"test_killed_subprocess_eval_resumes"},  # kill-and-resume of a subprocess
    # fresh `python` processes (each imports torch, a few seconds)
    "test_checkpoint": {"test_invalid_checkpoint_one_line_error"},
    "test_threads": {"test_cli_sets_the_policy_before_torch_loads"},
    "test_reconstruct": {"test_keep_freed_memory"},
    "test_mise": {"test_mise_is_model_free"},
    "test_executors": {  # worker processes: a process pool, a local Ray cluster, the grid through them
        "test_pool_equals_local_and_retries_a_killed_worker",
        "test_ray_equals_local_names_failures_and_retries_a_killed_worker",
        "test_ray_grid_gives_the_local_tables",
        "test_worker_killed_mid_cell_is_retried_resumes_and_gives_the_local_result",
        "test_gpus_pool_runs_cells_at_once_with_the_sequential_results",
    },
    "test_baselines": {  # retrieve -> eval -> compare through the CLI; the experiment grid with baselines
        "test_retrieve_oracle_eval_compare_round_trip",
        "test_experiment_baselines_add_labelled_rows_equal_to_standalone_retrieval",
    },
    "test_xattn": {  # a fresh process measuring peak memory; a training run
        "test_peak_memory_of_forward_backward_stays_far_below_the_matrix",
        "test_trainer_trains_saves_and_reloads_an_xattn_run",
    },
    "test_cluster_scripts": {  # the sbatch example run as SLURM would; gpu_check.sh in a fresh shell
        "test_slurm_train_example_requeues_on_the_time_limit_warning_and_the_requeued_job_continues",
        "test_gpu_check_without_cuda_says_not_run_and_exits_0",
    },
    "test_cuda": {  # training runs on the GPU, 2-process NCCL DDP
        "test_fp16_training_runs_the_grad_scaler_and_resume_restores_it",
        "test_syncbn_two_nccl_processes_follow_the_single_gpu_curve",
    },
}
"""Test module -> names of its e2e test functions (parameters left off), or None: the whole module is e2e."""


@pytest.hookimpl(tryfirst=True)  # before `-m` deselects by these markers
def pytest_collection_modifyitems(config, items) -> None:
    """Mark every test `e2e` (listed in E2E) or `unit`; a name in E2E that its module lacks is an error (a renamed
    test must not silently become a unit test)."""
    modules = {}
    for item in items:
        module = getattr(item, "module", None)
        stem = module.__name__.rsplit(".", 1)[-1] if module is not None else Path(str(item.fspath)).stem
        modules[stem] = module
        listed = E2E.get(stem, set())
        name = getattr(item, "originalname", None) or item.name.split("[")[0]
        e2e = stem in E2E and (listed is None or name in listed)
        item.add_marker(pytest.mark.e2e if e2e else pytest.mark.unit)
    stale = sorted(
        f"{stem}::{name}"
        for stem, module in modules.items()
        for name in E2E.get(stem) or ()
        if module is not None and not hasattr(module, name)
    )
    if stale:
        raise pytest.UsageError(f"tests/conftest.py E2E names tests that do not exist: {', '.join(stale)}")
