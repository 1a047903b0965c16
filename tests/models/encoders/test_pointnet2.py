"""PointNet2MSG: AG-Pose's sizes, the plugin contract, layout equivalence, checkpoint keys."""

from __future__ import annotations

import dataclasses
from importlib.metadata import entry_points

import pytest
import torch

from gce.geometry.pointops import farthest_point_sample, group_points, pairwise_sq_dist
from gce.models.encoders.pointnet2 import PointNet2MSG
from gce.testing import check_point_encoder

Config = PointNet2MSG.Config


def _pair(config: Config, dtype: torch.dtype = torch.float32):
    fast = PointNet2MSG(dataclasses.replace(config, layout="channels_last")).to(dtype)
    ref = PointNet2MSG(dataclasses.replace(config, layout="conv2d")).to(dtype)
    ref.load_state_dict(fast.state_dict())
    return fast, ref


def test_default_is_agpose_sized() -> None:
    model = PointNet2MSG(Config())
    # AG-Pose's PointNet2MSG: SA 1,888 / 10,944 / 42,368 / 166,656; FP1-FP4 49,664 / 148,480 /
    # 230,400
    # / 657,408; total 1,307,808.
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert [count(m) for m in model.SA_modules] == [1888, 10944, 42368, 166656]
    assert [count(m) for m in model.FP_modules] == [49664, 148480, 230400, 657408]
    assert count(model) == 1307808
    assert model.out_dim == 128 and model.in_features == 0
    xyz = model.example_inputs(1)[0]
    with torch.no_grad():
        assert model.eval()(xyz).shape == (1, 1024, 128)


@pytest.mark.parametrize(
    "config",
    [Config.tiny(), Config.tiny(in_features=4), Config.tiny(layout="conv2d")],
    ids=["tiny", "features", "conv2d"],
)
def test_plugin_contract(config: Config) -> None:
    declared = {ep.name for ep in entry_points(group="gce.encoders")}
    # The registry check runs once the entry point is declared in pyproject.toml.
    name = "pointnet2_msg" if "pointnet2_msg" in declared else None
    check_point_encoder(PointNet2MSG, config, name=name)


@pytest.mark.parametrize("in_features", [0, 2])
def test_layouts_are_the_same_function(in_features: int) -> None:
    torch.manual_seed(0)
    config = Config.tiny(in_features=in_features)
    fast, ref = _pair(config, torch.float64)
    xyz, features = fast.example_inputs(2)
    xyz = xyz.double().requires_grad_()
    features = features.double() if features is not None else None
    # Training mode (batch statistics) and gradients, in float64 to separate math from rounding.
    outs, grads = [], []
    for model in (fast, ref):
        model.train()
        out = model(xyz, features)
        (out * torch.linspace(-1, 1, out.shape[-1], dtype=out.dtype)).sum().backward()
        outs.append(out.detach())
        grads.append([p.grad for p in model.parameters()] + [xyz.grad.clone()])
        xyz.grad = None
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-9, atol=1e-10)
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-9)
    assert grads[0][-1].abs().sum() > 0  # grouped xyz carry gradient to the input points
    for name in ("running_mean", "running_var"):
        for (key, a), b in zip(fast.state_dict().items(), ref.state_dict().values(), strict=True):
            if key.endswith(name):
                torch.testing.assert_close(a, b)
    # Eval mode (BatchNorm folded into the matmuls on the fast path), float32.
    fast32, ref32 = fast.float().eval(), ref.float().eval()
    with torch.no_grad():
        torch.testing.assert_close(
            fast32(xyz.detach().float(), None if features is None else features.float()),
            ref32(xyz.detach().float(), None if features is None else features.float()),
            rtol=1e-4,
            atol=1e-5,
        )


def test_eval_mode_gradients_match_between_layouts() -> None:
    # A frozen (eval-mode) encoder inside a trained network: folded BatchNorm must differentiate.
    torch.manual_seed(3)
    fast, ref = _pair(Config.tiny(), torch.float64)
    for bn in fast.modules():
        if isinstance(bn, torch.nn.modules.batchnorm._BatchNorm):
            bn.running_mean.uniform_(-0.5, 0.5)
            bn.running_var.uniform_(0.5, 2.0)
    ref.load_state_dict(fast.state_dict())
    xyz = fast.example_inputs(2)[0].double()
    grads = []
    for model in (fast.eval(), ref.eval()):
        x = xyz.clone().requires_grad_()
        model(x).sin().sum().backward()
        grads.append([x.grad] + [p.grad for p in model.parameters()])
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-9)


def test_frozen_batchnorm_in_a_training_model() -> None:
    # Only the BatchNorms in eval mode (a common fine-tuning setup): running stats, no updates.
    torch.manual_seed(4)
    fast, ref = _pair(Config.tiny(), torch.float64)
    xyz = fast.example_inputs(2)[0].double()
    outs = []
    for model in (fast.train(), ref.train()):
        for bn in model.modules():
            if isinstance(bn, torch.nn.modules.batchnorm._BatchNorm):
                bn.eval()
        outs.append(model(xyz))
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(outs[0], fast.eval()(xyz), rtol=1e-9, atol=1e-10)
    # And the reverse: an eval-mode model whose BatchNorms use batch statistics.
    outs = []
    for model in (fast.eval(), ref.eval()):
        for bn in model.modules():
            if isinstance(bn, torch.nn.modules.batchnorm._BatchNorm):
                bn.train()
        outs.append(model(xyz))
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-9, atol=1e-10)


def test_loads_agpose_conv_weights_and_keys() -> None:
    model = PointNet2MSG(Config())
    state = model.state_dict()
    assert state["SA_modules.0.mlps.0.layer0.conv.weight"].shape == (16, 3)
    assert "SA_modules.3.mlps.1.layer2.normlayer.bn.running_var" in state
    assert state["FP_modules.0.mlp.layer1.conv.weight"].shape == (128, 128)
    assert state["FP_modules.3.mlp.layer0.conv.weight"].shape == (512, 768)
    # An official checkpoint stores 1x1 Conv2d weights (out, in, 1, 1).
    agpose = {
        k: (v.unsqueeze(-1).unsqueeze(-1) + 1.0 if k.endswith("conv.weight") else v)
        for k, v in state.items()
    }
    twin = PointNet2MSG(Config())
    twin.load_state_dict(agpose)
    assert torch.equal(
        twin.state_dict()["FP_modules.2.mlp.layer0.conv.weight"],
        state["FP_modules.2.mlp.layer0.conv.weight"] + 1.0,
    )


def test_near_origin_exclusion_flag_reaches_every_level() -> None:
    torch.manual_seed(1)
    config = Config.tiny(npoints=(24, 6), exclude_near_origin=True)
    xyz = torch.randn(1, 64, 3) * 0.03
    model = PointNet2MSG(config).eval()
    new_xyz, _, _ = model.SA_modules[0](xyz, None)
    assert (new_xyz[0, 1:].square().sum(-1) > 1e-3).all()
    default_xyz, _, _ = PointNet2MSG(Config.tiny(npoints=(24, 6))).eval().SA_modules[0](xyz, None)
    assert (default_xyz[0].square().sum(-1) <= 1e-3).any()


def test_fps_tie_rule_reaches_every_level() -> None:
    # A small object: 8 of 64 points beyond the 3.16 cm exclusion, so the first level's 24
    # samples run out of eligible points and the rest are ties that the two rules resolve apart.
    g = torch.Generator().manual_seed(3)
    xyz = torch.nn.functional.normalize(torch.randn(1, 64, 3, generator=g), dim=-1) * 0.02
    xyz[0, 1:9] *= 3.0
    outputs = {}
    for rule in ("kernel", "lowest_index"):
        config = Config.tiny(npoints=(24, 6), exclude_near_origin=True, fps_tie_rule=rule)
        model = PointNet2MSG(config).eval()
        assert {sa.fps_tie_rule for sa in model.SA_modules} == {rule}
        outputs[rule] = model.SA_modules[0](xyz, None)[0]
        expected_idx = farthest_point_sample(xyz, 24, exclude_near_origin=True, tie_rule=rule)
        assert torch.equal(outputs[rule], group_points(xyz, expected_idx))
    assert not torch.equal(outputs["kernel"], outputs["lowest_index"])
    assert Config().fps_tie_rule == "kernel"
    with pytest.raises(ValueError, match="fps_tie_rule must be one of kernel, lowest_index"):
        Config.tiny(fps_tie_rule="first")


def test_radii_act_on_the_input_units() -> None:
    # Each SA centre's features depend only on points within its largest radius.
    torch.manual_seed(2)
    model = PointNet2MSG(Config.tiny()).eval()
    xyz = model.example_inputs(1)[0]
    sa = model.SA_modules[0]
    new_xyz, feats, _ = sa(xyz, None)
    far = pairwise_sq_dist(new_xyz[:, :1], xyz)[0, 0] >= max(sa.radii) ** 2
    moved = xyz.clone()
    centre = new_xyz[0, 0]
    moved[0, far] = centre + 1.5 * (xyz[0, far] - centre)  # farther out, still outside
    _, feats_moved, _ = sa(moved, None)
    torch.testing.assert_close(feats[0, 0], feats_moved[0, 0])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"radii": ((0.1,), (0.2, 0.3))}, "radii, nsamples and sa_mlps"),
        ({"npoints": (8, 16)}, "non-increasing"),
        ({"fp_mlps": ((16,),)}, "fp_mlps has 1 levels"),
        ({"use_xyz": False}, "in_features"),
    ],
)
def test_invalid_config_is_rejected(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Config.tiny(**kwargs)


def test_bad_inputs_say_what_is_wrong() -> None:
    model = PointNet2MSG(Config.tiny())
    with pytest.raises(ValueError, match="only 16 points"):
        model(torch.zeros(1, 16, 3))
    with pytest.raises(ValueError, match="in_features=0"):
        model(torch.zeros(1, 64, 3), torch.zeros(1, 64, 2))
    with pytest.raises(ValueError, match=r"features must be \(B, N, 3\)"):
        PointNet2MSG(Config.tiny(in_features=3))(torch.zeros(1, 64, 3))


def test_torch_free_tie_rules_agree_with_pointops() -> None:
    from gce.config.components import encoders
    from gce.geometry import pointops

    assert encoders.FPS_TIE_RULES == pointops.FPS_TIE_RULES


def test_eval_centre_chunks_are_the_same_function(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without batch statistics an SA scale runs over chunks of centres: same features."""
    import gce.models.chunking as chunking

    torch.manual_seed(4)
    fast, ref = _pair(Config.tiny(in_features=2))
    fast.eval(), ref.eval()
    xyz, features = fast.example_inputs(2)
    with torch.no_grad():
        whole = fast(xyz, features)
        monkeypatch.setattr(chunking, "CHUNK_FLOATS", 64)  # a centre or two per chunk
        chunked = fast(xyz, features)
        # Equal up to the matmul blocking of a different row count.
        torch.testing.assert_close(chunked, whole, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(chunked, ref(xyz, features), rtol=1e-4, atol=1e-5)
