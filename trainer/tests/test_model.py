from dataclasses import replace

import pytest
import torch

from floorloc_trainer import config
from floorloc_trainer.model import SLoFT, count_params


def test_tiny_shapes_follow_the_bundle_contract():
    cfg = config.tiny()
    m = SLoFT(cfg).eval()
    c, kf, ki = cfg.dim, cfg.floorplan.tokens, cfg.image.tokens
    with torch.no_grad():
        pt = m.floorplan_encoder(torch.randn(1, 3, cfg.floorplan.size, cfg.floorplan.size))
        it = m.image_encoder(torch.randn(3, 3, cfg.image.size, cfg.image.size))
        agg = m.aggregator(it[None])
        heat, orient, kappa = m.fusion(it, pt.expand(3, -1, -1))
    assert pt.shape == (1, kf, c)
    assert it.shape == (3, ki, c)
    assert agg.shape == (1, ki, c)
    assert heat.shape == (3, 1, cfg.floorplan.size, cfg.floorplan.size)
    assert orient.shape == (3, 2) and kappa.shape == (3, 1)
    assert torch.allclose(orient.norm(dim=1), torch.ones(3), atol=1e-4)
    assert ((kappa > 0) & (kappa < 1)).all()


KINDS = ["attention", "pooled"]


@pytest.mark.parametrize("kind", KINDS)
def test_aggregator_starts_as_identity_and_accepts_one_to_seven_frames(kind):
    cfg = replace(config.tiny(), aggregator_kind=kind)
    m = SLoFT(cfg).eval()
    for frames in (1, 4, 7):
        x = torch.randn(1, frames, cfg.image.tokens, cfg.dim)
        with torch.no_grad():
            y = m.aggregator(x)
        # residual branches start at zero (and the attention aggregator's
        # target marker too): the last frame passes through
        assert torch.allclose(y, x[:, -1], atol=1e-6)


@pytest.mark.parametrize("kind", KINDS)
def test_aggregator_mixes_frames_once_trained(kind):
    cfg = replace(config.tiny(), aggregator_kind=kind)
    m = SLoFT(cfg).eval()
    for p in m.aggregator.parameters():
        torch.nn.init.normal_(p, std=0.05)
    x = torch.randn(1, 3, cfg.image.tokens, cfg.dim)
    x2 = x.clone()
    x2[:, 0] += torch.randn_like(x2[:, 0])  # change an earlier frame only
    with torch.no_grad():
        assert not torch.allclose(m.aggregator(x), m.aggregator(x2))


def test_depth_to_space_places_sub_cells_where_the_heatmap_says():
    cfg = config.tiny()
    m = SLoFT(cfg).eval()
    g, r = cfg.floorplan.grid, cfg.floorplan.patch
    sub = torch.zeros(1, r * r, g, g)
    sub[0, 2 * r + 1, 5, 7] = 1.0  # sub-cell (dy=2, dx=1) of grid cell (row 5, col 7)
    heat = sub.reshape(1, r, r, g, g).permute(0, 3, 1, 4, 2).reshape(1, 1, g * r, g * r)
    ys, xs = torch.nonzero(heat[0, 0], as_tuple=True)
    assert (int(ys), int(xs)) == (5 * r + 2, 7 * r + 1)


def test_paper_config_is_the_paper_size():
    cfg = config.paper()
    assert (cfg.floorplan.size, cfg.image.size, cfg.floorplan.patch) == (518, 630, 14)
    assert (cfg.floorplan.grid, cfg.image.grid) == (37, 45)
    m = SLoFT(cfg)
    assert 85e6 < count_params(m.image_encoder) < 88e6  # ViT-B/14
    assert 8e6 < count_params(m.aggregator) < 10e6  # ~9M as in the paper


@pytest.mark.parametrize("name", ["tiny", "tiny-geo", "tiny-yawctx"])
def test_shared_floorplan_training_path_equals_the_exported_path(name):
    cfg = config.get(name)
    m = SLoFT(cfg).eval()
    plans = torch.randn(2, cfg.floorplan.tokens, cfg.dim)
    img = torch.randn(6, cfg.image.tokens, cfg.dim)
    with torch.no_grad():
        a = m.fusion(img, plans.repeat_interleave(3, dim=0))
        b = m.fusion(img, plans, repeat=3)
    for x, y in zip(a, b):
        assert torch.allclose(x, y, atol=1e-5)


def test_yaw_context_reaches_cells_away():
    """With yaw_context each cell's orientation reads the plan grid 15 cells
    around it (dilations 1, 2, 4, 8), where tiny's two 3x3 blocks see 2."""
    cfg = config.get("tiny-yawctx")
    m = SLoFT(cfg).eval()
    g = cfg.floorplan.grid
    c = g // 2
    x = torch.randn(1, cfg.head_channels, g, g, requires_grad=True)
    m.fusion.yaw_ctx(x)[0, :, c, c].sum().backward()
    reach = x.grad[0].abs().sum(dim=0)
    assert reach[c, c + 15] > 0 and reach[c - 15, c] > 0
    assert reach[c, c + 16] == 0 and reach[c + 16, c] == 0
    assert SLoFT(config.tiny()).fusion.yaw_ctx is None


def test_folded_attention_equals_standard_attention():
    from floorloc_trainer.model import Attention

    torch.manual_seed(0)
    att = Attention(96, 4).eval()
    x, mem = torch.randn(6, 1, 96), torch.randn(2, 300, 96)
    with torch.no_grad():
        ref = att(x, mem.repeat_interleave(3, dim=0))
        got = att.forward_folded(x, mem, group=3)
    assert torch.allclose(ref, got, atol=1e-5)


def test_layer_norms_folded_into_their_linears_leave_the_block_unchanged():
    """SelfBlock.fold_norms (the exported form): the same outputs, spatial
    and query-only, with trained-looking scales and shifts."""
    import copy

    from floorloc_trainer.model import SelfBlock

    torch.manual_seed(0)
    block = SelfBlock(96, 4, 2.0).eval()
    for p in block.parameters():
        torch.nn.init.normal_(p, mean=0.5, std=0.5)
    folded = copy.deepcopy(block)
    folded.fold_norms()
    assert not folded.ln1.elementwise_affine and not folded.ln2.elementwise_affine
    x, mem = torch.randn(2, 256, 96), torch.randn(512, 7, 96)
    with torch.no_grad():
        assert torch.allclose(block(x), folded(x), rtol=1e-4, atol=1e-4)
        q = mem[:, -1:]
        assert torch.allclose(block.forward_query(q, mem), folded.forward_query(q, mem), rtol=1e-4, atol=1e-4)


def test_row_max_as_exported_is_the_row_max(tmp_path):
    """model.row_max exports rows up to 256 as MaxPool (one pass up to 64, two
    above where the length factors, a symbolic length padded to its cap) and
    longer rows as ReduceMax; onnxruntime gives the max of every row."""
    import numpy as np
    import onnx
    import onnxruntime as ort

    from floorloc_trainer.model import row_max

    shapes = {"short": (3, 40, 10), "two_pass": (4, 256, 256), "prime": (2, 6, 97), "one_d": (12,),
              "four_d": (2, 3, 5, 16), "long": (2, 3, 300), "frames": (2, 5, 3)}

    class Max(torch.nn.Module):
        def __init__(self, name):
            super().__init__()
            self.name = name

        def forward(self, x):
            return row_max(x, cap=7 if self.name == "frames" else None)

    frames = torch.export.Dim("frames", min=1, max=7)
    for name, shape in shapes.items():
        x = torch.randn(*shape)
        path = tmp_path / f"{name}.onnx"
        torch.onnx.export(Max(name), (x,), path, dynamo=True, opset_version=18, input_names=["x"],
                          dynamic_shapes={"x": {2: frames}} if name == "frames" else None)
        ops = {n.op_type for n in onnx.load(str(path)).graph.node}
        assert ("ReduceMax" in ops) == (name == "long") and ("MaxPool" in ops) == (name != "long"), (name, ops)
        sess = ort.InferenceSession(str(path))
        cases = [x] + ([torch.randn(2, 5, 1) - 100.0, torch.randn(2, 5, 7)] if name == "frames" else [])
        for z in cases:
            (got,) = sess.run(None, {"x": z.numpy()})
            assert np.array_equal(got, z.amax(dim=-1, keepdim=True).numpy()), name


def test_heatmap_softmax_factorises_into_cell_and_sub_cell():
    cfg = config.tiny()
    m = SLoFT(cfg).eval()
    for p in m.fusion.parameters():  # a trained-looking, non-uniform head
        torch.nn.init.normal_(p, std=0.1)
    g, r = cfg.floorplan.grid, cfg.floorplan.patch
    with torch.no_grad():
        heat, _, _, extra = m.fusion(torch.randn(2, cfg.image.tokens, cfg.dim),
                                     torch.randn(2, cfg.floorplan.tokens, cfg.dim), per_cell=True)
    p_pix = torch.softmax(heat.flatten(1), dim=1).reshape(2, g, r, g, r).sum(dim=(2, 4))  # mass per cell
    p_cell = torch.softmax(extra["cell"].flatten(1), dim=1).reshape(2, g, g)
    assert torch.allclose(p_pix, p_cell, atol=1e-5)


def test_room_spread_floods_a_room_and_stops_at_its_walls():
    """RoomSpread with a hand-set passability: a value at one cell of a
    room reaches every cell of it within `steps` and none across a wall."""
    from floorloc_trainer.model import RoomSpread

    s = RoomSpread(c=2, steps=12, channels=1)
    with torch.no_grad():
        s.pick.weight.zero_()
        s.pick.bias.zero_()
        s.pick.weight[0, 0] = 1.0  # spread input channel 0
        s.gate.weight.zero_()
        s.gate.weight[0, 1, 1, 1] = -50.0  # input channel 1 marks walls: closed
        s.gate.bias.fill_(10.0)  # elsewhere open
        s.out.weight.fill_(1.0)
    f = torch.zeros(1, 2, 10, 10)
    f[0, 1, :, 5] = 1.0  # a wall down column 5
    f[0, 0, 2, 1] = 1.0  # the room's label, left of it
    y = s(f)[0, 0]
    assert (y[:, :5] > 0.99).all(), "every cell left of the wall has it"
    assert (y[:, 5:] < 1e-6).all(), "no cell on or right of the wall"


def test_room_context_starts_as_the_plain_encoder():
    """The spread's output conv starts at zero, so `tiny-spread` begins as
    the tiny encoder with the same weights; both variants give the tokens
    the contract expects."""
    from floorloc_trainer.model import make_encoder

    torch.manual_seed(0)
    plain = make_encoder(config.tiny().floorplan, context=True).eval()
    x = torch.randn(1, 3, 192, 192)
    for name in ("tiny-spread", "tiny-attn"):
        cfg = config.get(name)
        enc = make_encoder(cfg.floorplan, context=True).eval()
        assert enc(x).shape == plain(x).shape == (1, cfg.floorplan.tokens, cfg.dim)
    spread = make_encoder(config.get("tiny-spread").floorplan, context=True).eval()
    spread.load_state_dict(plain.state_dict(), strict=False)
    assert torch.allclose(spread(x), plain(x))


@pytest.mark.parametrize("mlp_ratio", [2.0, 0.0])
def test_pooled_aggregator_folds_its_norms_exactly_and_reads_only_summaries_of_the_past(mlp_ratio):
    cfg = replace(config.tiny(), aggregator_kind="pooled", aggregator_mlp_ratio=mlp_ratio)
    agg = SLoFT(cfg).aggregator.eval()
    for p in agg.parameters():
        torch.nn.init.normal_(p, std=0.1)
    xs = [torch.randn(1, m, cfg.image.tokens, cfg.dim) for m in (1, 4, 7)]
    with torch.no_grad():
        before = [agg(x) for x in xs]
        agg.fold_norms()
        after = [agg(x) for x in xs]
        # a permutation of an earlier frame's tokens leaves its summaries, so the answer, as they were
        x = xs[2].clone()
        x[:, 0] = x[:, 0, torch.randperm(cfg.image.tokens)]
        permuted = agg(x)
    for b, a in zip(before, after):
        assert (b - a).abs().max() < 1e-5
    assert (permuted - after[2]).abs().max() < 1e-5
    assert not any(isinstance(m, torch.nn.LayerNorm) and m.elementwise_affine for m in agg.modules())


def test_an_aggregator_without_mlp_starts_from_a_bundles_as_that_one_with_its_mlp_dropped(tmp_path):
    import json

    from floorloc_trainer.retrain_aggregator import start_from_bundle

    cfg = replace(config.tiny(), aggregator_kind="pooled")
    old = SLoFT(cfg).aggregator.eval()
    for p in old.parameters():
        torch.nn.init.normal_(p, std=0.1)
    torch.save({"aggregator": old.state_dict()}, tmp_path / "aggregator.pt")
    (tmp_path / "manifest.json").write_text(json.dumps(
        {"config": cfg.to_dict(), "aggregator_weights": {"file": "aggregator.pt"}}))
    new = SLoFT(replace(cfg, aggregator_mlp_ratio=0.0)).aggregator.eval()
    assert new.mlp is None and count_params(new) < count_params(old)
    start_from_bundle(new, tmp_path)
    torch.nn.init.zeros_(old.mlp.fc2.weight)
    torch.nn.init.zeros_(old.mlp.fc2.bias)
    x = torch.randn(1, 5, cfg.image.tokens, cfg.dim)
    with torch.no_grad():
        assert (new(x) - old(x)).abs().max() < 1e-6
        assert (new(x) - x[:, -1]).abs().max() > 1e-2, "the read moves the tokens"


def test_the_last_frames_marker_goes_to_its_summaries_alone():
    # the marker is added through a one-hot over the frames (for tract); the same as adding it to the last
    from floorloc_trainer.model import softmax

    cfg = replace(config.tiny(), aggregator_kind="pooled", aggregator_mlp_ratio=0.0)
    agg = SLoFT(cfg).aggregator.eval()
    for p in agg.parameters():
        torch.nn.init.normal_(p, std=0.1)
    for m in (1, 3, 7):
        x = torch.randn(1, m, cfg.image.tokens, cfg.dim)
        with torch.no_grad():
            w = softmax(agg.pool(x).transpose(2, 3), dim=-1)
            summ = torch.matmul(w, x) + agg.slot
            summ = torch.cat([summ[:, :-1], summ[:, -1:] + agg.target], dim=1)
            memory = agg.ln_m(summ.reshape(1, m * agg.summaries, cfg.dim))
            want = x[:, -1] + agg.attn(agg.ln_q(x[:, -1]), memory)
            assert torch.equal(agg(x), want), m
