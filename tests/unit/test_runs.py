"""Run directories and logger mode of the recipes (doi_torchrl.pipeline.runs)."""

import json
import os

import pytest

from doi_torchrl.io import LockedError
from doi_torchrl.pipeline.runs import open_run_dir, wandb_configured


def prepare_out_dir(out_dir, signature: dict, overwrite: bool) -> bool:
    """:func:`open_run_dir`, the lock released at once: whether it resumes."""
    lock, resumed = open_run_dir(out_dir, signature, overwrite)
    lock.release()
    return resumed


def test_prepare_out_dir_resumes_same_and_names_keys_present_on_one_side(tmp_path):
    out = tmp_path / "run"
    assert prepare_out_dir(out, {"epsilon": 1, "seed": 0}, overwrite=False) is False
    assert json.loads((out / "config.json").read_text()) == {"epsilon": 1, "seed": 0}
    assert prepare_out_dir(out, {"epsilon": 1, "seed": 0}, overwrite=False) is True
    # a key whose value is null on one side and absent on the other still differs, by name
    (out / "checkpoints").mkdir()  # progress: another config is refused, naming the keys
    (out / "checkpoints" / "checkpoint.pt").write_bytes(b"0")
    with pytest.raises(FileExistsError, match=r"differs in \['extra'\]"):
        prepare_out_dir(out, {"epsilon": 1, "seed": 0, "extra": None}, overwrite=False)
    with pytest.raises(FileExistsError, match=r"differs in \['epsilon'\]"):
        prepare_out_dir(out, {"epsilon": 2, "seed": 0}, overwrite=False)
    (out / "metrics.json").write_text("{}")
    assert prepare_out_dir(out, {"epsilon": 2, "seed": 0}, overwrite=True) is False
    assert not (out / "metrics.json").exists() and not (out / "checkpoints").exists()
    # without progress (a run that failed before its first checkpoint) another config replaces it
    assert prepare_out_dir(out, {"epsilon": 3, "seed": 0}, overwrite=False) is False
    assert json.loads((out / "config.json").read_text()) == {"epsilon": 3, "seed": 0}


def test_wandb_is_offline_unless_configured(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.netrc
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.delenv("WANDB_MODE", raising=False)
    assert wandb_configured() is False
    monkeypatch.setenv("WANDB_API_KEY", "x" * 40)
    assert wandb_configured() is True
    monkeypatch.setenv("WANDB_MODE", "offline")  # an explicit mode wins
    assert wandb_configured() is False
    monkeypatch.delenv("WANDB_API_KEY")
    monkeypatch.delenv("WANDB_MODE")
    (tmp_path / ".netrc").write_text("machine api.wandb.ai\n  login user\n  password secret\n")
    (tmp_path / ".netrc").chmod(0o600)
    assert wandb_configured() is True


def test_open_run_dir_refuses_a_folder_this_or_another_process_holds(tmp_path):
    out = tmp_path / "run"
    lock, resumed = open_run_dir(out, {"epsilon": 1}, overwrite=False)
    assert resumed is False
    with lock:
        with pytest.raises(LockedError, match=rf"pid {os.getpid()}"):
            open_run_dir(out, {"epsilon": 1}, overwrite=True)
        assert json.loads((out / "config.json").read_text()) == {"epsilon": 1}
    assert prepare_out_dir(out, {"epsilon": 1}, overwrite=False) is True  # released


def test_the_numerics_signature_names_threads_cpu_kernels_and_torch():
    """Caches keyed on ``numerics_signature`` are not shared across thread counts, CPU vector
    instruction sets or torch versions (each changes floating-point sums)."""
    import torch

    from doi_torchrl import device
    from doi_torchrl.device import numerics_signature

    threads = torch.get_num_threads()
    one = numerics_signature("cpu")
    ftz = ":ftz" if device._flushed else ""  # flush_denormals, below
    assert one == (
        f"cpu:{threads}:{torch.backends.cpu.get_cpu_capability()}:torch{torch.__version__}{ftz}"
    )
    torch.set_num_threads(threads + 1)
    try:
        assert numerics_signature("cpu") != one
    finally:
        torch.set_num_threads(threads)


def test_flush_denormals_makes_subnormal_arithmetic_zero_and_keys_caches_apart():
    """After :func:`flush_denormals` (every recipe calls it first) a product in the subnormal
    range is 0 instead of a slow subnormal, and cached results carry it in their key."""
    import torch

    from doi_torchrl import device

    tiny = torch.tensor([1e-30])
    before = device._flushed  # (a recipe run in this process earlier turned it on)
    torch.set_flush_denormal(False)
    device._flushed = False
    try:
        assert (tiny * 1e-10).item() > 0.0  # 1e-40: subnormal, kept
        plain = device.numerics_signature("cpu")
        assert device.flush_denormals() is True  # x86 with SSE3: this machine's CPUs
        assert (tiny * 1e-10).item() == 0.0
        assert device.numerics_signature("cpu") == plain + ":ftz"
    finally:
        torch.set_flush_denormal(before)
        device._flushed = before
