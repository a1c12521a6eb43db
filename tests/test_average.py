"""`vldrive average` (apps/average.py): the weighted mean of checkpoints, checked before it reads
a tensor, loadable by the strict loader, with every refusal naming what differs."""
import dataclasses
import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from apps.average import average_checkpoints
from apps.cli import main as cli_main
from vldrive.checkpoint import load_checkpoint, save_checkpoint
from vldrive.config import VLDriveConfig
from vldrive.model import VLDrive
from vldrive.tokenizer import default_tokenizer


def _ckpt(path, seed, cfg=None, bn_steps=0):
    torch.manual_seed(seed)
    m = VLDrive(cfg or VLDriveConfig.from_name("vldrive-tiny")).eval()
    if bn_steps:
        for mod in m.modules():
            if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
                mod.num_batches_tracked.fill_(bn_steps)
    save_checkpoint(m, path, default_tokenizer(), metadata={"train": {"init": "base", "seed": seed}})
    return path


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    d = tmp_path_factory.mktemp("soup")
    return [_ckpt(d / f"s{i}", i) for i in range(3)]


def test_uniform_mean_is_the_elementwise_mean_and_loads_strictly(three, tmp_path):
    out = average_checkpoints(three, tmp_path / "avg")
    got = load_file(out / "model.safetensors")
    srcs = [load_file(p / "model.safetensors") for p in three]
    assert got.keys() == srcs[0].keys()
    n_float = 0
    for k, v in got.items():
        if v.is_floating_point():
            ref = (srcs[0][k].double() + srcs[1][k].double() + srcs[2][k].double()) / 3
            assert v.dtype == srcs[0][k].dtype
            # the float64 mean rounded once to float32: at most one float32 step away
            torch.testing.assert_close(v, ref.float(), rtol=2 ** -23, atol=0)
            n_float += 1
        else:
            assert torch.equal(v, srcs[0][k]), k
    assert n_float > 50
    # the sources differ, so the mean is none of them
    k = next(k for k, v in got.items() if v.is_floating_point() and v.numel() > 100)
    assert not any(torch.equal(got[k], s[k]) for s in srcs)
    model, tok = load_checkpoint(out)          # the strict serving loader takes it
    assert model.cfg == VLDriveConfig.from_name("vldrive-tiny")
    meta = json.loads((out / "config.json").read_text())["metadata"]["average_of"]
    assert [m["checkpoint"] for m in meta] == [str(p) for p in three]
    assert [m["weight"] for m in meta] == pytest.approx([1 / 3] * 3)
    assert all(len(m["sha256"]) == 64 for m in meta)
    assert meta[1]["metadata"]["train"]["seed"] == 1


def test_weights_are_normalised_and_a_one_hot_weight_copies_its_checkpoint(three, tmp_path):
    out = average_checkpoints(three, tmp_path / "w", weights=[0, 2, 0])
    got, ref = load_file(out / "model.safetensors"), load_file(three[1] / "model.safetensors")
    for k in ref:
        assert torch.equal(got[k], ref[k]), k
    out = average_checkpoints(three[:2], tmp_path / "w2", weights=[3, 1])
    got = load_file(out / "model.safetensors")
    a, b = (load_file(p / "model.safetensors") for p in three[:2])
    k = next(k for k, v in a.items() if v.is_floating_point() and v.numel() > 100)
    torch.testing.assert_close(got[k], (0.75 * a[k].double() + 0.25 * b[k].double()).float(),
                               rtol=2 ** -23, atol=0)


def test_the_average_of_copies_is_the_checkpoint_bit_for_bit(three, tmp_path):
    out = average_checkpoints([three[0], three[0]], tmp_path / "same")
    got, ref = load_file(out / "model.safetensors"), load_file(three[0] / "model.safetensors")
    for k in ref:
        assert torch.equal(got[k], ref[k]), k


@pytest.mark.parametrize("weights, msg", [
    ([1.0], "weights: 1 given for 2 checkpoints"),
    ([1.0, -1.0], "weights: must be >= 0 and not all zero"),
    ([0.0, 0.0], "weights: must be >= 0 and not all zero"),
    ([float("nan"), 1.0], "weights: must be >= 0 and not all zero"),
])
def test_bad_weights_are_refused_before_anything_is_written(three, tmp_path, weights, msg):
    with pytest.raises(ValueError, match=msg):
        average_checkpoints(three[:2], tmp_path / "bad", weights=weights)
    assert not (tmp_path / "bad").exists()


def test_one_checkpoint_is_refused(three, tmp_path):
    with pytest.raises(ValueError, match="checkpoints: need at least 2 to average, got 1"):
        average_checkpoints(three[:1], tmp_path / "one")


def test_another_config_is_refused_naming_the_field(three, tmp_path):
    base = VLDriveConfig.from_name("vldrive-tiny")
    other = dataclasses.replace(base, end_threshold=base.end_threshold / 2)
    o = _ckpt(tmp_path / "other", 5, cfg=other)
    with pytest.raises(ValueError, match=r"config: .*other differs from .* at 'end_threshold'"):
        average_checkpoints([three[0], o], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_another_tokenizer_is_refused(three, tmp_path):
    o = _ckpt(tmp_path / "tok", 6)
    t = json.loads((o / "tokenizer.json").read_text())
    (o / "tokenizer.json").write_text(json.dumps(t) + " ")
    with pytest.raises(ValueError, match="tokenizer: .*tok has another tokenizer than"):
        average_checkpoints([three[0], o], tmp_path / "out")


def test_a_missing_or_extra_key_is_named(three, tmp_path):
    o = _ckpt(tmp_path / "keys", 7)
    sd = load_file(o / "model.safetensors")
    gone = sorted(sd)[3]
    del sd[gone]
    save_file(sd, str(o / "model.safetensors"))
    with pytest.raises(ValueError, match=f"weights: key '{gone}' is in one of"):
        average_checkpoints([three[0], o], tmp_path / "out")


def test_integer_buffers_that_differ_are_refused(three, tmp_path):
    o = _ckpt(tmp_path / "bn", 8, bn_steps=5)
    with pytest.raises(ValueError, match=r"weights: integer tensor '.*num_batches_tracked' "
                                         r"differs between"):
        average_checkpoints([three[0], o], tmp_path / "out")


def test_cli_writes_the_average_and_reports_bad_input(three, tmp_path, capsys):
    assert cli_main(["average", str(three[0]), str(three[1]), "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    assert "0.500 × " in out and "(init base)" in out and "2 checkpoints -> " in out
    load_checkpoint(tmp_path / "c")
    assert cli_main(["average", str(three[0]), str(three[1]), "--out", str(tmp_path / "d"),
                     "--weights", "1,x"]) == 2
    assert "weights: must be comma-separated numbers, got '1,x'" in capsys.readouterr().err
    assert cli_main(["average", str(three[0]), str(tmp_path / "nope"),
                     "--out", str(tmp_path / "e")]) == 2
    assert "not found" in capsys.readouterr().err
