"""operators.vposer: the VPoser v2 network loads checkpoints of its architecture (generated here) and fails clearly."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tamaththul3d.operators import refine as rf
from tamaththul3d.operators import vposer as vp

from geometry_cases import make_case, make_keypoints, run_operator
from tamaththul3d.operators import align as al


def generated(seed=0) -> vp.VPoserV2:
    torch.manual_seed(seed)
    model = vp.VPoserV2()
    for m in model.modules():  # non-trivial batch-norm statistics, so that eval mode matters
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 2.0)
    return model.eval()


def test_parameter_names_are_human_body_prior_s():
    names = set(vp.VPoserV2().state_dict())
    for key in ("encoder_net.1.running_mean", "encoder_net.2.weight", "encoder_net.4.weight", "encoder_net.6.weight",
                "encoder_net.7.weight", "encoder_net.8.mu.weight", "encoder_net.8.logvar.bias",
                "decoder_net.0.weight", "decoder_net.3.weight", "decoder_net.5.weight"):
        assert key in names


@pytest.mark.parametrize("layout", ["lightning", "state_dict", "folder"])
def test_loads_checkpoints_and_encodes_identically(tmp_path, layout):
    model = generated()
    pose = torch.randn(8, 63) * 0.3
    expected = model.encode(pose).mean
    state = model.state_dict()
    if layout == "lightning":
        path = tmp_path / "V02_05_epoch=08_val_loss=0.03.ckpt"
        # As the trainer saves it: prefixed keys plus a body model buffer the network does not have.
        torch.save({"state_dict": {**{f"vp_model.{k}": v for k, v in state.items()},
                                   "bm.v_template": torch.zeros(3, 3)}, "epoch": 8}, path)
    elif layout == "state_dict":
        path = tmp_path / "vposer.pt"
        torch.save(state, path)
    else:
        (tmp_path / "V02_05" / "snapshots").mkdir(parents=True)
        torch.save({"state_dict": {f"vp_model.{k}": v for k, v in state.items()}},
                   tmp_path / "V02_05" / "snapshots" / "V02_05_epoch=13.ckpt")
        path = tmp_path / "V02_05"
    loaded = vp.load_vposer(path)
    torch.testing.assert_close(loaded.encode(pose).mean, expected)
    assert not any(p.requires_grad for p in loaded.parameters())
    energy = vp.prior_energy(loaded, pose.double())
    assert energy.shape == (8,) and torch.all(energy >= 0)
    decoded = loaded.decode(torch.zeros(2, vp.LATENT_DIM))
    assert decoded.shape == (2, 21, 3, 3)
    torch.testing.assert_close(decoded @ decoded.transpose(-1, -2), torch.eye(3).expand(2, 21, 3, 3), atol=1e-5, rtol=0)


def test_bad_checkpoints_fail_clearly(tmp_path):
    with pytest.raises(vp.VPoserError, match="does not exist"):
        vp.load_vposer(tmp_path / "nope.ckpt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(vp.VPoserError, match="cannot read"):
        vp.load_vposer(garbage)
    other = tmp_path / "other.pt"
    torch.save(torch.nn.Linear(63, 32).state_dict(), other)
    with pytest.raises(vp.VPoserError, match="not a VPoser v2"):
        vp.load_vposer(other)
    small = tmp_path / "small.pt"
    torch.save(vp.VPoserV2(num_neurons=64).state_dict(), small)
    with pytest.raises(vp.VPoserError, match="shape mismatches"):
        vp.load_vposer(small)
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(vp.VPoserError, match="holds no"):
        vp.load_vposer(tmp_path / "empty_dir")


def test_refinement_uses_the_prior_when_given(body_model, standin_model_dir, tmp_path):
    path = tmp_path / "vp.pt"
    torch.save(generated(1).state_dict(), path)
    body, hands, truth = make_case(body_model, n=8, seed=2, shoulder_noise=0.2)
    aligned = run_operator(al.AlignOperator, body_model, {"body": body, "hands": hands})
    keypoints = make_keypoints(truth)
    settings = dataclasses.replace(rf.RefineSettings.from_config(rf.RefineConfig(joints="shoulders"), camera="weak_perspective"),
                                   iterations=10, weight_pose_prior=10.0)
    without = rf.refine_tables(aligned, keypoints, body_model, settings)["body_pose"]
    with_prior = rf.refine_tables(aligned, keypoints, body_model, settings, vp.load_vposer(path))["body_pose"]
    assert np.abs(with_prior - without).max() > 1e-4
    op = rf.RefineOperator.from_run_config(rf_config(str(path), standin_model_dir))
    op.setup()
    assert isinstance(op._heavy_vposer, vp.VPoserV2)
    with pytest.raises(vp.VPoserError):
        rf.RefineOperator.from_run_config(rf_config(str(tmp_path / "missing.ckpt"), standin_model_dir)).setup()


def rf_config(path, model_dir):
    from tamaththul3d.workflow.config import Config
    return Config().replace(refine={"vposer_checkpoint": path}, body_model={"path": str(model_dir)})
