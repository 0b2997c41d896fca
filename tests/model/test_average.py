"""Averaging checkpoints (``xvo average``, :func:`xvo.model.checkpoint.average_checkpoints`)."""

import json

import pytest
import torch
from safetensors.torch import load_file

from xvo.cli import main
from xvo.errors import InputError
from xvo.model import XVO, build_model, load_model, model_config
from xvo.model.checkpoint import average_checkpoints, read_sidecar


def _perturbed(seed: int, scale: float = 0.05) -> XVO:
    """The seed-0 small teacher with every floating tensor moved by seeded noise: a stand-in for
    a fine-tune of one start (same configuration, nearby weights, BatchNorm statistics included)."""
    torch.manual_seed(0)
    model = build_model(model_config("small")).eval()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in model.state_dict().items():
            if t.is_floating_point():
                t.add_(scale * torch.randn(t.shape, generator=g, dtype=t.dtype).abs()
                       if "running_var" in name else scale * torch.randn(t.shape, generator=g, dtype=t.dtype))
    return model


@pytest.fixture(scope="module")
def members(tmp_path_factory) -> list:
    """Three saved stand-in fine-tunes of one start (seeds 0, 1, 2), built once."""
    d = tmp_path_factory.mktemp("members")
    return [_perturbed(s).save(d / f"m{s}.safetensors", training={"steps": 10 * (s + 1)}) for s in range(3)]


@pytest.mark.parametrize("count", [2, 3])
def test_soup_holds_the_mean_of_every_weight_and_the_members_training_records(tmp_path, members, count):
    paths = members[:count]
    out = average_checkpoints(paths, tmp_path / "soup" / "model.safetensors")
    soup, members = load_file(str(out)), [load_file(str(p)) for p in paths]
    assert set(soup) == set(members[0])
    for name, t in soup.items():
        assert t.dtype == members[0][name].dtype
        if t.is_floating_point():
            want = torch.stack([m[name].double() for m in members]).mean(0).to(t.dtype)
            torch.testing.assert_close(t, want, rtol=0, atol=0)
        else:  # BatchNorm's batch counter: the first member's
            assert torch.equal(t, members[0][name])
    meta = read_sidecar(out)
    assert [m["training"] for m in meta["training"]["averaged_from"]] == [{"steps": 10 * (s + 1)} for s in range(count)]
    assert meta["config"] == read_sidecar(paths[0])["config"]


def test_soup_of_a_checkpoint_with_itself_predicts_like_it_and_a_real_soup_does_not(tmp_path, members):
    pa, pb = members[1], members[2]
    a, b = load_model(pa).eval(), load_model(pb).eval()
    same = load_model(average_checkpoints([pa, pa], tmp_path / "aa.safetensors")).eval()
    soup = load_model(average_checkpoints([pa, pb], tmp_path / "ab.safetensors")).eval()
    x = torch.rand(2, 6, *a.config.input_size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ya, yb, ys = a(x).pose, b(x).pose, soup(x).pose
        torch.testing.assert_close(same(x).pose, ya)
    assert not torch.allclose(ys, ya) and not torch.allclose(ys, yb)
    assert not torch.allclose(ys[0], ys[1])  # the soup still reads its input


def test_other_configuration_or_tensors_is_a_clear_error(tmp_path, members):
    a = members[1]
    other = build_model(model_config("small", overrides=["head.hidden=32"])).save(tmp_path / "other.safetensors")
    with pytest.raises(InputError, match=r"other model configuration .*head\.hidden"):
        average_checkpoints([a, other], tmp_path / "soup.safetensors")
    with pytest.raises(InputError, match="at least two"):
        average_checkpoints([a], tmp_path / "soup.safetensors")
    with pytest.raises(InputError, match="overwrite"):
        average_checkpoints([a, a], a)
    assert not (tmp_path / "soup.safetensors").exists()


def test_a_foreign_file_beside_the_output_is_never_replaced_without_force(tmp_path, members, capsys):
    from xvo.cli import main

    foreign = tmp_path / "results.json"
    foreign.write_text('{"mine": 1}\n')
    args = ["average", str(members[0]), str(members[1]), "--out", str(tmp_path / "results.safetensors")]
    assert main(args) == 2
    assert "not an xvo checkpoint" in capsys.readouterr().err and foreign.read_text() == '{"mine": 1}\n'
    assert not (tmp_path / "results.safetensors").exists()
    assert main([*args, "--force"]) == 0 and "xvo-checkpoint" in foreign.read_text()
    assert main(args) == 0  # a soup it wrote is replaced as any rerun would


def test_a_checkpoint_with_nan_weights_is_refused(tmp_path, members):
    model = _perturbed(1)
    with torch.no_grad():
        next(model.parameters()).view(-1)[0] = float("nan")
    bad = model.save(tmp_path / "bad.safetensors")
    good = members[2]
    with pytest.raises(InputError, match="NaN"):
        average_checkpoints([good, bad], tmp_path / "soup.safetensors")


def test_cli_writes_the_soup_and_user_mistakes_exit_2(tmp_path, members, capsys):
    import shutil

    for name, src in (("a", members[1]), ("b", members[2])):
        (tmp_path / "runs" / name).mkdir(parents=True)
        shutil.copy(src, tmp_path / "runs" / name / "model.safetensors")
        shutil.copy(src.with_suffix(".json"), tmp_path / "runs" / name / "model.json")
    a = tmp_path / "runs" / "a" / "model.safetensors"
    out = tmp_path / "soup.safetensors"
    assert main(["average", str(a), str(tmp_path / "runs" / "b"), "--out", str(out)]) == 0
    assert "average of 2 checkpoints" in capsys.readouterr().out
    assert json.loads(out.with_suffix(".json").read_text())["training"]["averaged_from"][1]["weights"].endswith(
        "b/model.safetensors")
    assert main(["average", str(a), str(tmp_path / "missing.safetensors"), "--out", str(tmp_path / "x.safetensors")]) == 2
    assert "missing.safetensors" in capsys.readouterr().err
    assert main(["average", str(a), str(a), "--out", str(tmp_path / "runs")]) == 2
    assert "folder" in capsys.readouterr().err
