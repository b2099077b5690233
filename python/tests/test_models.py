"""Shapes, parameter counts and configuration errors of the three networks."""

from __future__ import annotations

import pytest
import torch

from derain.models import (
    DerainNetConfig,
    build_model,
    flops_per_frame,
    model_config,
    model_kind,
    model_name,
    parameter_count,
)
from derain.models.derain_net import window_median

torch.set_num_threads(1)


@pytest.mark.parametrize("width", [4, 8, 16])
def test_derain_net_maps_frames_to_frames_in_tanh_range(width):
    model = build_model("derain_net", {"width": width}).eval()
    x = torch.rand(2, 3, 256, 256)
    with torch.no_grad():
        y = model(x)
    assert y.shape == x.shape
    assert y.min() >= -1 and y.max() <= 1


def test_derain_net_structure_follows_the_paper():
    model = build_model("derain_net", {"width": 8})
    encoder_convs = [m for stage in model.encoder for m in stage if isinstance(m, torch.nn.Conv2d)]
    assert [c.stride for c in encoder_convs] == [(2, 2)] * 6  # 256 -> 4 in six stride-2 steps
    assert all(c.kernel_size == (4, 4) for c in encoder_convs)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.encoder[0])  # encoder input
    assert all(any(isinstance(m, torch.nn.BatchNorm2d) for m in stage) for stage in model.encoder[1:])
    assert isinstance(model.code[-1], torch.nn.Sigmoid)
    assert isinstance(model.head[-1], torch.nn.Tanh)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.head)  # decoder output
    assert [f.mix[0].kernel_size for f in model.fuse] == [(1, 1)] * 6  # skip fusion at 4 ... 128
    # the 1x1 code: spatial size 1 after the 4x4 head convolution
    feats = torch.rand(1, 3, 256, 256)
    for stage in model.encoder:
        feats = stage(feats)
    assert feats.shape[-2:] == (4, 4)
    assert model.code(feats).shape == (1, 100, 1, 1)


def test_derain_net_parameters_grow_with_width():
    counts = [parameter_count(build_model("derain_net", {"width": w})) for w in (8, 16, 32)]
    assert counts[0] < counts[1] < counts[2]
    # the dominant 4x4 convolutions scale with width squared
    assert 3.0 < counts[2] / counts[1] < 4.2


def test_pilotnet_shape_and_parameter_count():
    model = build_model("pilotnet").eval()
    assert parameter_count(model) == 252_219  # "about 250k" (Bojarski et al. 2016)
    with torch.no_grad():
        y = model(torch.rand(3, 3, 66, 200) * 255)
    assert y.shape == (3, 1)


def test_pilotnet_normalises_inside_the_network():
    model = build_model("pilotnet").eval()
    first = model.features[0]
    with torch.no_grad():
        grey = torch.full((1, 3, 66, 200), 127.5)
        out = first(grey / 127.5 - 1.0)
        assert torch.allclose(out, first.bias.view(1, -1, 1, 1).expand_as(out), atol=1e-6)


def test_prenet_shape_and_parameter_count():
    model = build_model("prenet").eval()
    assert parameter_count(model) == 168_963  # "about 169k" (Ren et al. 2019)
    x = torch.rand(1, 3, 32, 48)
    with torch.no_grad():
        assert model(x).shape == x.shape


def test_prenet_stages_refine_the_estimate():
    torch.manual_seed(0)
    x = torch.rand(1, 3, 24, 24)
    one = build_model("prenet", {"stages": 1})
    two = build_model("prenet", {"stages": 2})
    two.load_state_dict(one.state_dict())
    with torch.no_grad():
        assert not torch.allclose(one(x), two(x))


def test_flops_are_counted():
    small, large = (flops_per_frame(build_model("derain_net", {"width": w})) for w in (4, 8))
    assert 0 < small < large
    assert flops_per_frame(build_model("pilotnet")) > 2 * 24 * 25 * 3 * 31 * 98  # at least the first conv


def test_registry_round_trip_and_errors():
    model = build_model("derain_net", {"width": 4})
    assert model_name(model) == "derain_net" and model_kind("derain_net") == "derain"
    assert model_kind("pilotnet") == "steering"
    assert model_config(model)["width"] == 4
    with pytest.raises(ValueError, match="unknown model"):
        build_model("resnet")
    with pytest.raises(ValueError, match="unknown derain_net config keys"):
        build_model("derain_net", {"depth": 3})
    with pytest.raises(ValueError, match="width"):
        DerainNetConfig(width=0)
    with pytest.raises(ValueError, match="encoder_activation"):
        DerainNetConfig(encoder_activation="gelu")


@pytest.mark.parametrize("width", [4, 16])
def test_residual_variant_starts_as_the_identity(width):
    torch.manual_seed(0)
    model = build_model("derain_net", {"width": width, "residual": True}).eval()
    x = torch.rand(2, 3, 256, 256)
    with torch.no_grad():
        assert torch.equal(model(x), x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = model(x.contiguous(memory_format=torch.channels_last))
    assert torch.allclose(y.float(), x, atol=1e-2)  # the bf16 path too (one bf16 rounding of the input)
    # and it is not stuck there: one step moves it
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    torch.nn.functional.mse_loss(model(x), x * 0.5).backward()
    optimizer.step()
    with torch.no_grad():
        assert not torch.equal(model.eval()(x), x)


def test_residual_variant_costs_what_the_paper_network_costs():
    paper = build_model("derain_net", {"width": 16})
    product = build_model("derain_net", {"width": 16, "residual": True})
    assert parameter_count(paper) == parameter_count(product)
    assert flops_per_frame(product) == flops_per_frame(paper)


def test_temporal_variant_derains_the_last_frame_of_its_window_at_little_extra_cost():
    torch.manual_seed(0)
    model = build_model("derain_net", {"width": 4, "residual": True, "frames": 3}).eval()
    window = torch.rand(2, 9, 256, 256)
    with torch.no_grad():
        assert torch.equal(model(window), window[:, 6:])  # identity on the current (last) frame
    assert model.encoder[0][0].in_channels == 9
    single = build_model("derain_net", {"width": 16, "residual": True})
    temporal = build_model("derain_net", {"width": 16, "residual": True, "frames": 3})
    assert flops_per_frame(single) < flops_per_frame(temporal) <= 1.5 * flops_per_frame(single)
    with pytest.raises(ValueError, match="frames must be in 1..16"):
        DerainNetConfig(frames=0)


def test_window_median_is_the_per_pixel_median():
    torch.manual_seed(0)
    for count in (2, 3, 4, 5):
        frames = [torch.rand(2, 3, 5, 7) for _ in range(count)]
        expected = torch.stack(frames).median(dim=0).values  # torch's is the lower median too
        assert torch.equal(window_median(frames), expected)


def test_gated_temporal_variant_starts_as_the_identity_and_learns_to_take_earlier_pixels():
    torch.manual_seed(0)
    model = build_model("derain_net", {"width": 4, "residual": True, "frames": 3, "fusion": "gates"})
    window = torch.rand(2, 9, 256, 256)
    with torch.no_grad():
        assert torch.equal(model.eval()(window), window[:, 6:])
    assert model.head[0].out_channels == 3 + 3  # a correction, two earlier frames and the median
    # the target is the window's median, which only the gates can give: training moves toward it
    target = window_median([window[:, 3 * k : 3 * k + 3] for k in range(3)])
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(30):
        optimizer.zero_grad()
        loss = torch.nn.functional.mse_loss(model.train()(window), target)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]
    single = build_model("derain_net", {"width": 16, "residual": True})
    gated = build_model("derain_net", {"width": 16, "residual": True, "frames": 3, "fusion": "gates"})
    assert flops_per_frame(gated) <= 1.5 * flops_per_frame(single)


def test_gated_fusion_needs_a_residual_temporal_network():
    with pytest.raises(ValueError, match="fusion='gates' needs residual=True and frames >= 2"):
        DerainNetConfig(residual=True, fusion="gates")
    with pytest.raises(ValueError, match="fusion='gates' needs residual=True"):
        DerainNetConfig(frames=3, fusion="gates")
    with pytest.raises(ValueError, match="fusion must be"):
        DerainNetConfig(frames=3, residual=True, fusion="attention")
