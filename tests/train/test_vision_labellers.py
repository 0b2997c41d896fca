"""The model labellers: torchvision's Mask R-CNN and RAFT, and GLPDepth, loaded from weights files
saved from randomly initialised networks (the real files are hundreds of MB and not shipped).

They need torchvision (the optional extra ``xvo[labellers]``) and skip without it; CI runs them in
a second environment (``.ci/run``, ``pytest -m labellers``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xvo.cli import main
from xvo.errors import InputError, MissingFileError


def _torchvision():
    try:
        import torchvision
    except Exception as e:  # absent, or built for another torch
        pytest.skip(f"torchvision not importable ({type(e).__name__}): install xvo[labellers]")
    return torchvision


pytestmark = pytest.mark.labellers
FRAMES = np.random.default_rng(0).integers(0, 256, (2, 64, 96, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def maskrcnn_file(tmp_path_factory):
    _torchvision()
    from torchvision.models.detection import maskrcnn_resnet50_fpn

    torch.manual_seed(0)
    net = maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=91)
    path = tmp_path_factory.mktemp("w") / "maskrcnn.pth"
    torch.save(net.state_dict(), path)
    return path


@pytest.mark.parametrize("coco, layout", [(3, 1), (1, 2)])  # car -> vehicle, person -> pedestrian
def test_maskrcnn_from_a_weights_file_maps_coco_classes(maskrcnn_file, coco, layout):
    from xvo.train.label.vision import MaskRCNNSeg

    seg = MaskRCNNSeg.load(weights=maskrcnn_file)
    assert seg.record()["weights_sha256"].startswith("sha256:") and seg.record()["weights"] == str(maskrcnn_file)
    with torch.no_grad():  # every box is confidently of class ``coco``
        seg.model.roi_heads.box_predictor.cls_score.bias[coco] = 20.0
    seg.model.roi_heads.detections_per_img = 5
    m = seg.masks(FRAMES)
    assert m.shape == (2, 64, 96) and m.dtype == np.uint8
    assert set(np.unique(m)) <= {0, layout} and (m == layout).any()


def test_maskrcnn_missing_weights_is_one_line(tmp_path, monkeypatch, capsys):
    _torchvision()
    from xvo.train.label.vision import MaskRCNNSeg

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "hub"))
    with pytest.raises(MissingFileError, match=r"checkpoints/maskrcnn_resnet50_fpn_coco-bf2d0c1e\.pth: Mask R-CNN"):
        MaskRCNNSeg.load()
    assert main(["label", "--data", str(tmp_path), "--aux", "seg"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth" in err and "--download" in err


def test_raft_from_a_weights_file(tmp_path, maskrcnn_file):
    _torchvision()
    from torchvision.models.optical_flow import raft_small

    from xvo.train.label.vision import RAFTFlow

    torch.manual_seed(0)
    path = tmp_path / "raft_small.pth"
    torch.save(raft_small(weights=None).state_dict(), path)
    r = RAFTFlow.load(small=True, weights=path)
    r.updates = 2
    f, v = r.flow(FRAMES[:1, :38, :90], FRAMES[1:, :38, :90])  # below RAFT's 128 px: resized up and back
    assert f.shape == (1, 38, 90, 2) and v.shape == (1, 38, 90) and np.isfinite(f).all()
    with pytest.raises(InputError, match=r"maskrcnn\.pth: does not hold torchvision RAFT small"):
        RAFTFlow.load(small=True, weights=maskrcnn_file)


def test_glpdepth_from_a_weights_file(tmp_path):
    from safetensors.torch import save_file

    from xvo.train.label.glpdepth import MAX_DEPTH, GLPDepth, GLPDepthLabeller

    torch.manual_seed(0)
    net = GLPDepth()
    n = sum(p.numel() for p in net.parameters())
    assert 61e6 < n < 62e6  # GLPDepth NYU's size (MiT-b4 encoder + decoder)
    path = tmp_path / "glp.pth"
    torch.save({"model": {f"module.{k}": v for k, v in net.state_dict().items()}}, path)  # as its training saves
    lab = GLPDepthLabeller.load(path)
    lab.work_size = (64, 96)
    d, v = lab.depth(FRAMES[:1])
    assert d.shape == (1, 64, 96) and v.all() and 0 < d.min() and d.max() < MAX_DEPTH
    with torch.no_grad():
        ref = net.eval()(torch.from_numpy(FRAMES[:1]).permute(0, 3, 1, 2).float() / 255)[:, 0].numpy()
    np.testing.assert_allclose(d, ref, rtol=1e-4, atol=1e-4)  # same weights, same function
    del net
    small = tmp_path / "head.safetensors"
    save_file({"last_layer_depth.0.weight": torch.zeros(64, 64, 3, 3)}, str(small))
    with pytest.raises(InputError, match=r"head\.safetensors: does not hold GLPDepth"):
        GLPDepthLabeller.load(small)
