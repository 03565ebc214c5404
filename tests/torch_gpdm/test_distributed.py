"""Data-parallel training on torch.distributed: two gloo processes on this machine give the same
objective, gradients and fitted parameters as one process (with early stopping too), and a rank that
dies, or whose early-stopping check fails, is a clear error."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.distributed import FrameShard, shard_model
from torch_gpdm.training import fit

WORKER = Path(__file__).with_name("distributed_worker.py")
sys.path.insert(0, str(WORKER.parent))
from distributed_worker import early_stopping_fit  # noqa: E402  (the worker's own run, on one process)


def _flight(n=150, seed=0):
    t = np.arange(n) / 10.0
    rng = np.random.default_rng(seed)
    basis = np.stack([np.sin(t), np.cos(t), np.sin(2 * t + 0.3)], 1)
    return basis @ rng.normal(size=(3, 7)) + 0.02 * rng.normal(size=(n, 7))


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _two_ranks(mode: str, data: Path, out: Path, timeout: float = 240.0):
    env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(_free_port()), "WORLD_SIZE": "2"}
    procs = [subprocess.Popen([sys.executable, str(WORKER), mode, str(data), str(out)],
                              env={**env, "RANK": str(rank), "LOCAL_RANK": str(rank)},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for rank in range(2)]
    results = []
    for proc in procs:
        stdout, stderr = proc.communicate(timeout=timeout)
        results.append((proc.returncode, stderr))
    return results


@pytest.fixture
def data(tmp_path):
    path = tmp_path / "flight.npy"
    np.save(path, _flight())
    return path


def test_two_processes_give_the_single_process_objective_and_gradients(tmp_path, data):
    results = _two_ranks("gradient", data, tmp_path / "grads.pt")
    assert all(code == 0 for code, _ in results), results
    shared = torch.load(tmp_path / "grads.pt")
    model = GPDM(np.load(data), 2, inducing=12)
    model.update_w()
    value = model.neg_log_posterior()
    value.backward()
    torch.testing.assert_close(shared["w"], model.w.detach(), rtol=1e-10, atol=0)
    assert float(shared["value"]) == pytest.approx(float(value.detach()), rel=1e-11)
    for name, param in model.named_parameters():
        if param.grad is not None:
            torch.testing.assert_close(shared["grads"][name], param.grad, rtol=1e-8, atol=1e-8, msg=name)


def test_two_processes_fit_the_single_process_model(tmp_path, data):
    results = _two_ranks("fit", data, tmp_path / "state.pt")
    assert all(code == 0 for code, _ in results), results
    shared = torch.load(tmp_path / "state.pt")
    model = GPDM(np.load(data), 2, inducing=12)
    fit(model, rounds=4)
    for name, value in model.state_dict().items():
        torch.testing.assert_close(shared[name], value, rtol=1e-6, atol=1e-6, msg=name)


def test_two_processes_stop_early_at_the_single_process_round_with_its_model(tmp_path, data):
    results = _two_ranks("early", data, tmp_path / "early.pt")
    assert all(code == 0 for code, _ in results), results
    shared = torch.load(tmp_path / "early.pt")
    model, history = early_stopping_fit(np.load(data), {"inducing": 12}, distributed=False)
    assert history.stopped_early and history.rounds < 10  # the case being tested: a stop and an earlier round kept
    assert (shared["best_round"], shared["rounds"], shared["stopped_early"]) == (history.best_round, history.rounds,
                                                                               True)
    assert [r for r, _ in shared["checks"]] == [r for r, _ in history.validation]
    np.testing.assert_allclose([v for _, v in shared["checks"]], [v for _, v in history.validation], rtol=1e-6)
    for name, value in model.state_dict().items():
        torch.testing.assert_close(shared["state"][name], value, rtol=1e-6, atol=1e-6, msg=name)


def test_a_failing_check_on_rank_zero_is_a_clear_error_on_the_other_rank(tmp_path, data):
    (code0, err0), (code1, err1) = _two_ranks("early-dies", data, tmp_path / "none.pt", timeout=120)
    assert code0 == 7 and "the scorer broke" in err0, err0
    # told by rank 0 at once, not left to time out in the next collective
    assert code1 == 6 and "rank 0's early-stopping check raised an error" in err1, err1


def test_a_rank_that_dies_is_a_clear_error_not_a_hang(tmp_path, data):
    (code0, err0), (code1, _) = _two_ranks("die", data, tmp_path / "none.pt", timeout=120)
    assert code1 == 3
    assert code0 == 5 and "another rank died" in err0, err0
    assert not (tmp_path / "none.pt").exists()


def test_a_rank_that_cannot_reach_the_others_is_a_clear_error():
    # rank 1 of 2, and no rank 0 listening at the address: the store's connection times out
    env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(_free_port()), "WORLD_SIZE": "2",
           "RANK": "1"}
    code = ("from torch_gpdm.distributed import DistributedError, init_from_environment\n"
            "try:\n    init_from_environment(timeout_s=2)\n"
            "except DistributedError as error:\n    print(error)\n    raise SystemExit(4)\n")
    ran = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert ran.returncode == 4, ran.stderr[-2000:]
    assert "rank 1 of 2 could not join the process group at 127.0.0.1:" in ran.stdout
    assert "check that every rank was started" in ran.stdout


def _fit_on_one_and_on_torchrun(tmp_path, data, options: list[str]) -> tuple[GPDM, GPDM, str]:
    """``torch-gpdm fit DATA *options`` on one process and under torchrun on two: both checkpoints, and
    the torchrun run's standard output."""
    single, shared = tmp_path / "single.pt", tmp_path / "shared.pt"
    app = [sys.executable, "-m", "torch_gpdm.app", "fit", str(data), *options]
    subprocess.run([*app, "--out", str(single)], check=True, capture_output=True, timeout=240)
    run = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                          "-m", "torch_gpdm.app", "fit", str(data), *options, "--out", str(shared)],
                         capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stderr[-2000:]
    return GPDM.load(single), GPDM.load(shared), run.stdout


def _same_parameters(one: GPDM, two: GPDM) -> None:
    for name, value in one.state_dict().items():
        torch.testing.assert_close(two.state_dict()[name], value, rtol=1e-6, atol=1e-6, msg=name)


def test_torchrun_fit_writes_one_checkpoint_like_a_single_process(tmp_path, data):
    one, two, stdout = _fit_on_one_and_on_torchrun(tmp_path, data, ["--latent-dim", "2", "--inducing", "12",
                                                                   "--rounds", "3"])
    assert "on 2 processes" in stdout
    _same_parameters(one, two)


def test_torchrun_fit_with_early_stopping_keeps_the_single_process_round(tmp_path, data):
    one, two, stdout = _fit_on_one_and_on_torchrun(tmp_path, data, ["--latent-dim", "2", "--inducing", "12",
                                                                   "--rounds", "10", "--early-stopping", "2", "1"])
    assert "on 2 processes" in stdout and "kept round" in stdout
    assert one.metadata["fit"]["stopped_early"]  # the case being tested: a stop, and an earlier round kept
    assert two.metadata["fit"]["best_round"] == one.metadata["fit"]["best_round"] < one.metadata["fit"]["rounds"]
    assert [r for r, _ in two.metadata["fit"]["validation"]] == [r for r, _ in one.metadata["fit"]["validation"]]
    _same_parameters(one, two)


def test_exact_models_and_impossible_shards_are_refused(tmp_path):
    with pytest.raises(ValueError, match="sparse GPDM"):
        shard_model(GPDM(_flight(), 2), 0, 2)
    with pytest.raises(ValueError, match="rank 2"):
        shard_model(GPDM(_flight(), 2, inducing=8), 2, 2)
    # uneven shares: three ranks over 150 frames, sizes differing by at most one, covering every frame
    model = GPDM(_flight(), 2, inducing=8)
    shards = [FrameShard(**vars(shard_model(model, r, 3))) for r in range(3)]
    covered = sorted(i for s in shards for i in range(150)[s.frames])
    assert covered == list(range(150))
    env = {**os.environ, "WORLD_SIZE": "2"}
    env.pop("RANK", None)
    np.save(tmp_path / "d.npy", _flight())
    ran = subprocess.run([sys.executable, "-m", "torch_gpdm.app", "fit", str(tmp_path / "d.npy"), "--out",
                          str(tmp_path / "m.pt")], env=env, capture_output=True, text=True, timeout=120)
    assert ran.returncode == 2 and "--inducing" in ran.stderr, ran.stderr
    ran = subprocess.run([sys.executable, "-m", "torch_gpdm.app", "fit", str(tmp_path / "d.npy"), "--inducing", "8",
                          "--weights", "lbfgs", "--out", str(tmp_path / "m.pt")], env=env, capture_output=True,
                         text=True, timeout=120)
    assert ran.returncode == 2 and "closed form only" in ran.stderr, ran.stderr
    assert not (tmp_path / "m.pt").exists()
