"""Checkpoints: bit-identical round trips, no arbitrary unpickling, typed errors, atomic writes."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM, CheckpointError
from torch_gpdm.training import fit

import reference_gpdm as ref


def trained(order: int, output: str, kernel: str = "linear+rbf", dtype=None) -> GPDM:
    sequences, _, _ = ref.circle_cycle(order + 10, lengths=(30, 25), D=7)
    if dtype is not None:
        sequences = [torch.tensor(s, dtype=dtype) for s in sequences]
    model = GPDM(sequences, 2, order=order, output=output, kernel=kernel, channels=[f"ch{i}" for i in range(7)])
    fit(model, rounds=3, iterations=5)
    return model


CASES = [(2, "velocity", "linear+rbf"), (2, "position", "rbf"), (1, "position", "linear+rbf"), (1, "velocity", "linear")]


@pytest.mark.parametrize("order, output, kernel", CASES)
def test_round_trip_is_bit_identical(tmp_path, order, output, kernel):
    model = trained(order, output, kernel)
    path = model.save(tmp_path / "model.pt", metadata={"note": "walk", "rounds": 3})
    assert Path(path) == tmp_path / "model.pt" and path.is_file()
    loaded = GPDM.load(path)
    assert loaded.metadata == {"note": "walk", "rounds": 3}
    assert loaded.spec == model.spec and loaded.kernel_name == model.kernel_name
    assert loaded.channels == model.channels and loaded.lengths.tolist() == model.lengths.tolist()
    for (name, a), (name_b, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert name == name_b and a.dtype == b.dtype and torch.equal(a, b), name
    for balance in (1.0, "auto"):
        assert float(loaded.neg_log_posterior(balance).detach()) == float(model.neg_log_posterior(balance).detach())
    assert torch.equal(loaded.mean_trajectory(12), model.mean_trajectory(12))
    for a, b in zip(loaded.project(model.X.detach()), model.project(model.X.detach())):
        assert torch.equal(a, b)
    sample = lambda m: m.simulate(8, samples=3, generator=torch.Generator().manual_seed(5))
    assert torch.equal(sample(loaded), sample(model))
    # the loaded model trains on: w closed form and gradients work, amp stays fixed
    loaded.neg_log_posterior().backward()
    assert loaded.obs_kernel.log_params.grad[1] == 0


def test_round_trip_float32_and_module_functions(tmp_path):
    from torch_gpdm import checkpoint

    model = trained(2, "velocity", dtype=torch.float32)
    # folders are created
    path = checkpoint.write(tmp_path / "nested" / "dir" / "m32.pt", model.config(), model.state_dict())
    loaded = GPDM.load(path, map_location="cpu")
    assert loaded.X.dtype == torch.float32
    assert torch.equal(loaded.X, model.X) and torch.equal(loaded.mean, model.mean)
    assert float(loaded.neg_log_posterior().detach()) == float(model.neg_log_posterior().detach())


def test_load_uses_weights_only(tmp_path, monkeypatch):
    path = trained(1, "position").save(tmp_path / "m.pt")
    seen = []
    real_load = torch.load

    def spy(*args, **kwargs):
        seen.append(kwargs.get("weights_only"))
        return real_load(*args, **kwargs)

    monkeypatch.setattr(torch, "load", spy)
    GPDM.load(path)
    assert seen and all(flag is True for flag in seen)


class _Payload:
    """Unpickling this object would run ``open(marker, "w")``: creating the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_pickled_object_is_refused(tmp_path):
    model = trained(1, "position")
    good = model.save(tmp_path / "good.pt")
    payload = torch.load(good, weights_only=True)
    marker = tmp_path / "pwned"
    payload["metadata"] = {"evil": _Payload(marker)}
    evil = tmp_path / "evil.pt"
    torch.save(payload, evil)
    with pytest.raises(CheckpointError, match="evil.pt"):
        GPDM.load(evil)
    assert not marker.exists()


def test_missing_file_names_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="no_such_model.pt"):
        GPDM.load(tmp_path / "no_such_model.pt")
    (tmp_path / "a_folder.pt").mkdir()
    with pytest.raises(FileNotFoundError, match="a_folder.pt"):
        GPDM.load(tmp_path / "a_folder.pt")


def test_truncated_and_corrupt_files(tmp_path):
    data = trained(2, "velocity").save(tmp_path / "m.pt").read_bytes()
    cases = {
        "truncated.pt": data[: len(data) // 2],
        "tail_cut.pt": data[:-10],
        "empty.pt": b"",
        "garbage.pt": bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)),
        "text.pt": b"not a checkpoint\n",
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(CheckpointError, match=name):
            GPDM.load(tmp_path / name)


def _rewrite(tmp_path, name, change):
    source = trained(2, "velocity").save(tmp_path / "source.pt")
    payload = torch.load(source, weights_only=True)
    change(payload)
    target = tmp_path / name
    torch.save(payload, target)
    return target


def test_future_version_is_refused(tmp_path):
    path = _rewrite(tmp_path, "future.pt", lambda p: p.update(version=p["version"] + 1))
    with pytest.raises(CheckpointError, match="version"):
        GPDM.load(path)
    path = _rewrite(tmp_path, "textversion.pt", lambda p: p.update(version="1"))
    with pytest.raises(CheckpointError, match="version"):
        GPDM.load(path)


@pytest.mark.parametrize(
    "name, change",
    [
        ("foreign.pt", lambda p: p.update(format="something/else")),
        ("nostate.pt", lambda p: p.pop("state")),
        ("noconfig.pt", lambda p: p.pop("config")),
        ("badshape.pt", lambda p: p["state"].update(X=p["state"]["X"][:-1])),
        ("badw.pt", lambda p: p["state"].update(log_w=p["state"]["log_w"][:-1])),
        ("badlengths.pt", lambda p: p["config"].update(lengths=[30, 20])),
        ("badconfig.pt", lambda p: p["config"].update(order=3)),
    ],
)
def test_inconsistent_contents_are_refused(tmp_path, name, change):
    with pytest.raises(CheckpointError, match=name):
        GPDM.load(_rewrite(tmp_path, name, change))


def test_latent_dim_disagreeing_with_config_is_refused(tmp_path):
    path = _rewrite(tmp_path, "badq.pt", lambda p: p["state"].update(X=p["state"]["X"][:, :1].contiguous()))
    with pytest.raises(CheckpointError, match="badq.pt"):
        GPDM.load(path)


def test_plain_torch_file_is_not_a_checkpoint(tmp_path):
    torch.save({"X": torch.zeros(3)}, tmp_path / "plain.pt")
    with pytest.raises(CheckpointError, match="plain.pt"):
        GPDM.load(tmp_path / "plain.pt")
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    with pytest.raises(CheckpointError, match="tensor.pt"):
        GPDM.load(tmp_path / "tensor.pt")


def test_atomic_write_keeps_old_content(tmp_path, monkeypatch):
    first, second = trained(1, "position"), trained(2, "velocity")
    path = first.save(tmp_path / "model.pt")
    before = path.read_bytes()
    real_save = torch.save

    def crash_midway(obj, f, *args, **kwargs):
        buffer = io.BytesIO()
        real_save(obj, buffer, *args, **kwargs)
        f.write(buffer.getvalue()[:100])  # half-written ...
        raise OSError("disk full")  # ... then the write fails

    monkeypatch.setattr(torch, "save", crash_midway)
    with pytest.raises(OSError, match="disk full"):
        second.save(path)
    with pytest.raises(OSError, match="disk full"):
        second.save(tmp_path / "new.pt")
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["model.pt"]  # no temp file, no half-written new file
    assert GPDM.load(path).spec == first.spec


def test_interrupt_leaves_no_temp_file(tmp_path, monkeypatch):
    def interrupted(obj, f, *args, **kwargs):
        f.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", interrupted)
    with pytest.raises(KeyboardInterrupt):
        trained(1, "position").save(tmp_path / "model.pt")
    assert os.listdir(tmp_path) == []


def test_a_killed_save_leaves_nothing_the_next_save_keeps(tmp_path):
    import os

    import numpy as np

    from torch_gpdm import GPDM

    rng = np.random.default_rng(0)
    model = GPDM([rng.normal(size=(20, 4))], latent_dim=2)
    dead = 2**22 + 4321  # above the default pid_max: no process has it
    leftover = tmp_path / f".model.pt.{dead}.x1y2z3.tmp"
    leftover.write_bytes(b"half a checkpoint")
    live = tmp_path / f".model.pt.{os.getpid()}.a1b2c3.tmp"
    live.write_bytes(b"being written")
    model.save(tmp_path / "model.pt")
    assert not leftover.exists() and live.exists()
    assert GPDM.load(tmp_path / "model.pt").n_frames == 20
