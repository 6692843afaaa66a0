"""Shared test setup: deterministic, small, offline."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
# `vega_hf.commands.cli.main` sets torch's thread count for the command it runs; tests that call it in-process
# keep the one thread set below for the rest of the session.
os.environ.setdefault("VEGA_HF_NUM_THREADS", "1")

import pytest  # noqa: E402


def pytest_configure(config):
    # The pytest-xdist controller (-n N with N >= 1, not itself a worker) runs no test: it is spared the import
    # of torch (~2 s of CPU beside the workers). Workers and a run without workers import it here.
    if os.environ.get("PYTEST_XDIST_WORKER") or not config.getoption("numprocesses", None):
        import torch

        # One intra-op thread: the test models are tiny, and with two OpenMP threads any other busy process on a
        # 2-core machine makes each op spin-wait (measured: 22 ms vs 3.2 s per tiny training step).
        torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    import torch

    torch.manual_seed(0)
    yield


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Every test starts with the one thread set above: code under test that sets torch's thread count (a recipe
    choosing os.cpu_count() threads) would otherwise leave it set for every later test of this process, each op
    then spin-waiting for a second thread on a busy 2-core machine."""
    yield
    import torch

    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)


@pytest.fixture(scope="module")
def data_path(tmp_path_factory):
    """A saved synthetic dataset of 8 example rows (real schema) for the training and recipe tests."""
    from vega_hf.testing_utils import synthetic_rows

    path = tmp_path_factory.mktemp("synthetic") / "rows"
    synthetic_rows(8).save_to_disk(str(path))
    return str(path)


# pytest-xdist hands whole files to its workers in collection order (--dist loadfile --no-loadscope-reorder in
# pyproject's addopts). Starting the longest files first, those that run subprocesses (the two-process training
# run, the CLI interpreters, Ray, Chromium) between in-process ones so that two of them rarely meet, keeps both
# workers busy to the end; by test count (xdist's default order) these few-test files came last and ran alone.
LONGEST_FIRST = (
    "test_recipes.py", "test_pdm_golden.py", "test_cli_quiet.py", "test_release_parity.py", "test_ray_scaleout.py",
    "test_embedded_model.py", "test_serve_browser.py", "test_pipeline.py", "test_ablations.py", "test_cli_startup.py",
    "test_training.py", "test_modeling.py", "test_conversion.py", "test_readme.py", "test_hostile_conversion.py",
    "test_sim_expert.py", "test_instruction_consistency.py", "test_eval_sim.py", "test_past_action_dropout.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the other files keep their order
