"""SLoFT in PyTorch: dual encoder, one-query transformer decoder, heads, and
the sequence aggregator. Every piece is written with plain ops (matmul,
softmax, conv, reshape) so that the ONNX export runs in tract unchanged.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .config import EncoderConfig, ModelConfig
from .geometry import DIRS, VIEW_OFFSETS


def softmax(x: torch.Tensor, dim: int, cap: int | None = None) -> torch.Tensor:
    """softmax written as exp(x - max) / sum. The same function as
    torch.softmax, but it exports as elementwise ops and reductions: tract's
    Softmax op pays a fixed cost per row, which made the many short rows of
    this model (per-cell yaw bins, sub-cell pixels, room types, attention
    over a few frames) cost tens of milliseconds. (exp(x - logsumexp(x))
    is the same function too, but computes every exp twice.) `cap`: an upper
    bound on the length of `dim` where the exported length is symbolic (the
    frames of a sequence). Over the last axis only (every caller's)."""
    if dim not in (-1, x.dim() - 1):
        raise ValueError("softmax here runs over the last axis")
    e = torch.exp(x - row_max(x, cap))
    return e / e.sum(dim=-1, keepdim=True)


def row_max(x: torch.Tensor, cap: int | None = None) -> torch.Tensor:
    """x.amax(dim=-1, keepdim=True). Exported, short rows (up to 256) take
    their maximum by MaxPool over the last axis: tract's ReduceMax costs
    0.25-0.75 us per row whatever its length (1.3 ms for the 2,304 rows of
    10 room types, where its MaxPool takes 0.014 ms), while over long rows
    (a ViT's 1,374 keys) it beats a pool with a long window. A symbolic
    length (at most `cap`) is padded with -inf to cap first, so the pool's
    window is static; rows longer than 64 are pooled in two passes. The
    value is the same either way (a max is exact)."""
    n = x.shape[-1]
    if not torch.compiler.is_exporting() or (isinstance(n, int) and n > 256):
        return x.amax(dim=-1, keepdim=True)
    lead = x.shape[:-1]
    if not isinstance(n, int):
        if cap is None or cap > 256:
            raise ValueError("row_max over a symbolic length needs a cap of at most 256")
        # (the exported length's upper bound is the cap, so nothing is cut off)
        pad = torch.full((*lead, cap), -math.inf, dtype=x.dtype, device=x.device)
        x, n = torch.cat([x, pad], dim=-1)[..., :cap], cap
    # pooled as [N, C, L]: the leading axes as they are where there are two
    # (a reshape of a matmul's output into other rows costs a copy in tract)
    y = x if x.dim() == 3 else x.reshape(-1, x.shape[-2] if x.dim() > 1 else 1, n)
    first = next((k for k in range(int(math.isqrt(n)), 1, -1) if n % k == 0), 1) if n > 64 else 1
    if first > 1:
        y = F.max_pool1d(y, first)
        n //= first
    return F.max_pool1d(y, n).reshape(*lead, 1)


def mean_rows(x: torch.Tensor) -> torch.Tensor:
    """x [B, L, C] -> [B, C], the mean over L written as a matmul with a
    constant row of 1/L: tract's reduction over a middle axis took ~1 ms for
    a 2304 x 96 floorplan; the matmul takes microseconds."""
    w = torch.full((1, x.shape[1]), 1.0 / x.shape[1], dtype=x.dtype, device=x.device)
    return torch.matmul(w, x)[:, 0]


@torch.no_grad()
def fold_layer_norms(module: nn.Module, pairs) -> None:
    """For export: each named LayerNorm of module moves its scale and shift
    into the linear layers it feeds (LN(x) W^T + b = n(x) (W diag g)^T +
    (b + W s), n(x) the normalised x) and is left without them. The same
    function; a LayerNorm folded already is skipped."""
    for name, linears in pairs:
        ln = getattr(module, name)
        if not ln.elementwise_affine:
            continue
        for lin in linears:
            lin.bias += lin.weight @ ln.bias
            lin.weight *= ln.weight
        setattr(module, name, nn.LayerNorm(ln.normalized_shape, eps=ln.eps, elementwise_affine=False))


def fold_all_norms(model: nn.Module) -> nn.Module:
    """Every block of model that folds its LayerNorms, folded (in place)."""
    for block in list(model.modules()):
        if isinstance(block, (SelfBlock, PooledAggregator)):
            block.fold_norms()
    return model


class Attention(nn.Module):
    """Multi-head attention with explicit matmuls (exports to plain ONNX ops)."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, zero_out: bool = False):
        super().__init__()
        assert dim % heads == 0, "dim must divide into heads"
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)
        self.drop = nn.Dropout(dropout)
        if zero_out:  # start as identity inside a residual branch
            nn.init.zeros_(self.out.weight)
            nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, cap: int | None = None) -> torch.Tensor:
        """cap: an upper bound on a symbolic memory length (softmax)."""
        b, lq, c = x.shape
        lk = memory.shape[1]
        h = self.heads
        d = c // h
        q = self.q(x).reshape(b, lq, h, d).transpose(1, 2)
        v = self.v(memory).reshape(b, lk, h, d).transpose(1, 2)
        if not torch.compiler.is_exporting():
            # training and evaluation in PyTorch: the fused kernel, the same function (3x faster
            # forward and backward for the image encoder's 256 tokens of 24 per head on CPU)
            k = self.k(memory).reshape(b, lk, h, d).transpose(1, 2)
            p = self.drop.p if self.training else 0.0
            y = F.scaled_dot_product_attention(q, k, v, dropout_p=p).transpose(1, 2).reshape(b, lq, c)
            return self.out(y)
        k = self.k(memory).reshape(b, lk, h, d).permute(0, 2, 3, 1)
        att = softmax(torch.matmul(q, k) * (1.0 / math.sqrt(d)), dim=-1, cap=cap)
        y = torch.matmul(self.drop(att), v).transpose(1, 2).reshape(b, lq, c)
        return self.out(y)

    def forward_folded(self, x: torch.Tensor, memory: torch.Tensor, group: int = 1,
                       cap: int | None = None) -> torch.Tensor:
        """The same attention for a few queries over many memory tokens, with
        the key and value projections moved to the query side:

            score_h(i) = (Wq_h x + bq_h) . (Wk_h m_i + bk_h)
                       = (Wk_h^T (Wq_h x + bq_h)) . m_i + const(x)
            out_h      = sum_i a_i (Wv_h m_i + bv_h) = Wv_h (sum_i a_i m_i) + bv_h

        (the constant cancels in the softmax, the weights sum to one). Nothing
        is projected per memory token, so the cost is O(L h c) instead of
        O(L c^2): the fusion stage never re-projects the floorplan tokens.

        x [B*group, lq, c] against memory [B, L, c]: `group` consecutive
        query rows share one memory (the training path's shared floorplans);
        `cap` bounds a symbolic L (softmax).
        """
        n, lq, c = x.shape
        b = memory.shape[0]
        h = self.heads
        d = c // h
        # per head one [rows, d] x [d, c] matmul (not one tiny matmul per row)
        q = self.q(x).reshape(n * lq, h, d).transpose(0, 1)  # [h, rows, d]
        qk = torch.matmul(q, self.k.weight.reshape(h, d, c))  # [h, rows, c]
        qk = qk.transpose(0, 1).reshape(b, group * lq * h, c)
        att = softmax(torch.matmul(qk, memory.transpose(1, 2)) * (1.0 / math.sqrt(d)), dim=-1, cap=cap)
        pooled = torch.matmul(self.drop(att), memory).reshape(n * lq, h, c).transpose(0, 1)  # [h, rows, c]
        y = torch.matmul(pooled, self.v.weight.reshape(h, d, c).transpose(1, 2))  # [h, rows, d]
        return self.out(y.transpose(0, 1).reshape(n, lq, c) + self.v.bias)


class Mlp(nn.Module):
    def __init__(self, dim: int, ratio: float, dropout: float = 0.0, zero_out: bool = False):
        super().__init__()
        hidden = int(dim * ratio)
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)
        if zero_out:
            nn.init.zeros_(self.fc2.weight)
            nn.init.zeros_(self.fc2.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.drop(F.gelu(self.fc1(x))))


class SelfBlock(nn.Module):
    """Pre-LN transformer encoder block (ViT and aggregator)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float = 0.0,
                 zero_out: bool = False, layer_scale: float | None = None):
        super().__init__()
        self.ln1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dropout, zero_out)
        self.ln2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, mlp_ratio, dropout, zero_out)
        self.drop = nn.Dropout(dropout)
        self.ls1 = nn.Parameter(torch.full((dim,), layer_scale)) if layer_scale else None
        self.ls2 = nn.Parameter(torch.full((dim,), layer_scale)) if layer_scale else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.ln1(x)
        a = self.attn(y, y)
        x = x + self.drop(a * self.ls1 if self.ls1 is not None else a)
        m = self.mlp(self.ln2(x))
        return x + self.drop(m * self.ls2 if self.ls2 is not None else m)

    @torch.no_grad()
    def fold_norms(self) -> None:
        """For export: each LayerNorm's scale and shift moved into the linear
        layers it feeds (LN(x) W^T + b = n(x) (W diag g)^T + (b + W s), n(x)
        the normalised x), and the LayerNorms left without them. The same
        function; tract then does not apply a broadcast scale and shift to
        every token (0.75 ms of the aggregator's 7.7 over seven frames).
        A second call changes nothing."""
        fold_layer_norms(self, (("ln1", (self.attn.q, self.attn.k, self.attn.v)), ("ln2", (self.mlp.fc1,))))

    def forward_query(self, x: torch.Tensor, memory: torch.Tensor, cap: int | None = None) -> torch.Tensor:
        """The block for the rows x only, attending over memory (which holds
        x's rows among others): the rows of memory that are not queried
        are never projected (Attention.forward_folded)."""
        a = self.attn.forward_folded(self.ln1(x), self.ln1(memory), cap=cap)
        x = x + self.drop(a * self.ls1 if self.ls1 is not None else a)
        m = self.mlp(self.ln2(x))
        return x + self.drop(m * self.ls2 if self.ls2 is not None else m)


class ViTEncoder(nn.Module):
    """DINOv2-style ViT with registers; returns the patch tokens only."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.patch = nn.Conv2d(3, cfg.dim, cfg.patch, stride=cfg.patch)
        self.cls = nn.Parameter(torch.zeros(1, 1, cfg.dim))
        self.registers = nn.Parameter(torch.zeros(1, cfg.registers, cfg.dim))
        self.pos = nn.Parameter(torch.randn(1, 1 + cfg.tokens, cfg.dim) * 0.02)
        self.blocks = nn.ModuleList(
            SelfBlock(cfg.dim, cfg.heads, cfg.mlp_ratio, layer_scale=1e-5) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = x.shape[0]
        t = self.patch(x).flatten(2).transpose(1, 2)
        t = torch.cat([self.cls.expand(n, -1, -1), t], dim=1) + self.pos
        t = torch.cat([t[:, :1], self.registers.expand(n, -1, -1), t[:, 1:]], dim=1)
        for blk in self.blocks:
            t = blk(t)
        return self.norm(t)[:, 1 + self.cfg.registers:]


def conv_bn(cin: int, cout: int, stride: int = 1, k: int = 3, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, dilation * (k // 2), dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class ResBlock(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.a = conv_bn(c, c)
        self.b = nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.b(self.a(x)))


class RoomSpread(nn.Module):
    """Features spread from cell to cell through a learned passability.

    The cells of one room share its type, but its label sits in one place:
    a 1x1 conv picks what to spread, a 3x3 conv says how far a cell lets it
    in (a wall should say 0), and `steps` times every cell takes the larger of
    its value and its gated 3x3 neighbourhood's maximum, a flood fill that
    walls stop. Max pooling is cheap in tract, and this runs once per
    building (the floorplan stage).
    """

    def __init__(self, c: int, steps: int, channels: int = 32):
        super().__init__()
        self.steps = steps
        self.pick = nn.Conv2d(c, channels, 1)
        self.gate = nn.Conv2d(c, 1, 3, padding=1)
        nn.init.constant_(self.gate.bias, 2.0)  # open at the start
        self.out = nn.Conv2d(channels, c, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.pick(f))
        g = torch.sigmoid(self.gate(f))
        for _ in range(self.steps):
            h = torch.maximum(h, g * F.max_pool2d(h, 3, 1, 1))
        return f + self.out(h)


class GridAttention(nn.Module):
    """Self-attention blocks over a feature grid (with a learned position per cell)."""

    def __init__(self, c: int, grid: int, blocks: int = 2, heads: int = 4):
        super().__init__()
        self.pos = nn.Parameter(torch.randn(1, grid * grid, c) * 0.02)
        self.blocks = nn.ModuleList(SelfBlock(c, heads, 2.0, layer_scale=1e-2) for _ in range(blocks))

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        n, c, h, w = f.shape
        t = f.flatten(2).transpose(1, 2) + self.pos
        for blk in self.blocks:
            t = blk(t)
        return t.transpose(1, 2).reshape(n, c, h, w)


class CNNEncoder(nn.Module):
    """A small residual CNN whose output grid becomes the tokens.

    For the floorplan (`context=True`) two further stride-2 stages add room
    and building-scale context, brought back to the token grid by nearest
    upsampling: the floorplan is encoded once per building, so this cost is
    paid at registration, not per frame.
    """

    def __init__(self, cfg: EncoderConfig, context: bool):
        super().__init__()
        self.cfg = cfg
        layers: list[nn.Module] = []
        cin = 3
        for w, n in zip(cfg.widths, cfg.blocks):
            layers.append(conv_bn(cin, w, stride=2))
            layers.extend(ResBlock(w) for _ in range(n))
            cin = w
        self.body = nn.Sequential(*layers)
        self.context = context
        if context:
            self.down1 = nn.Sequential(conv_bn(cin, cin * 2, stride=2), ResBlock(cin * 2))
            self.down2 = nn.Sequential(conv_bn(cin * 2, cin * 2, stride=2), ResBlock(cin * 2))
            self.lat1 = nn.Conv2d(cin * 2, cin, 1)
            self.lat2 = nn.Conv2d(cin * 2, cin, 1)
            self.mix = conv_bn(cin, cin)
        if cfg.room_context not in ("", "spread", "attn") or (cfg.room_context and not context):
            raise ValueError(f"room_context {cfg.room_context!r}: '', 'spread' or 'attn', floorplan only")
        self.spread = RoomSpread(cin, cfg.room_steps) if cfg.room_context == "spread" else None
        self.attn = GridAttention(cin * 2, cfg.grid // 2) if cfg.room_context == "attn" else None
        self.proj = nn.Conv2d(cin, cfg.dim, 1)
        self.pos = nn.Parameter(torch.randn(1, cfg.tokens, cfg.dim) * 0.02)
        # residual branches at zero: blocks added to a trained encoder start as the identity
        self.blocks = nn.ModuleList(SelfBlock(cfg.dim, cfg.attn_heads, 2.0, zero_out=True)
                                    for _ in range(cfg.attn_blocks))
        self.norm = nn.LayerNorm(cfg.dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.body(x)
        if self.context:
            d1 = self.down1(f)
            if self.attn is not None:
                d1 = self.attn(d1)
            d2 = self.down2(d1)
            f = f + F.interpolate(self.lat1(d1), scale_factor=2.0, mode="nearest") \
                + F.interpolate(self.lat2(d2), scale_factor=4.0, mode="nearest")
            f = self.mix(f)
            if self.spread is not None:
                f = self.spread(f)
        t = self.proj(f).flatten(2).transpose(1, 2) + self.pos
        for blk in self.blocks:
            t = blk(t)
        return self.norm(t)


def make_encoder(cfg: EncoderConfig, context: bool) -> nn.Module:
    if cfg.kind == "vit":
        return ViTEncoder(cfg)
    if cfg.kind == "cnn":
        return CNNEncoder(cfg, context)
    raise ValueError(f"unknown encoder kind {cfg.kind!r}")


class PlanWalls(nn.Module):
    """The plan side of the geometric match, read off the floorplan image:
    a small fully convolutional net predicts per cell of a fine grid
    (`walls_fine` cells a side, 2 per token cell for tiny) whether a wall
    passes through it and whether that wall is a window; each token cell's
    rays then march through that map.

    The march, per token cell and direction (`DIRS`, plan yaw convention): the
    ray passes fine step m with probability T_m = prod_{i<=m} (1 - wall_i),
    cells outside the plan count as walls, so

        E[distance] = f/2 + sum_m T_m   (fine cells, f per token cell; reported in
                                          token cells, as a log)
        P(window)   = sum_m (T_{m-1} - T_m) window_m.

    Token cell centres sit on fine-cell corners, so the fine cell a ray is in
    after t steps is the centre's plus (floor(t cos), floor(-t sin)): one
    offset per direction and step, the same for every cell. The march is
    one Gather per direction into the padded map (indices computed in the
    graph from [steps] offsets and [cells] bases: no large constants).

    Trained on its own against the world's wall cells (floorloc_trainer.walls)
    and frozen: the rest of the model trains on its marched output,
    precomputed per training plan, and at run time it is part of the
    floorplan stage, computed once per building."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        g, fine = cfg.floorplan.grid, cfg.walls_fine
        if fine % g or cfg.floorplan.size % fine:
            raise ValueError("walls_fine must be a multiple of the token grid and divide the floorplan size")
        stride = cfg.floorplan.size // fine
        if stride not in (1, 2, 4):
            raise ValueError("the wall map's stride must be 1, 2 or 4 plan pixels")
        w = cfg.walls_width
        layers: list[nn.Module] = [conv_bn(3, w // 2)]
        cin = w // 2
        for _ in range(int(math.log2(stride))):
            layers.append(conv_bn(cin, w, stride=2))
            cin = w
        for d in (1, 2, 4):
            layers.append(nn.Sequential(nn.Conv2d(cin, w, 3, 1, d, dilation=d, bias=False), nn.BatchNorm2d(w),
                                        nn.ReLU(inplace=True)))
            cin = w
        layers.append(nn.Conv2d(cin, 2, 1))
        self.net = nn.Sequential(*layers)
        self.g, self.fine, self.f = g, fine, fine // g
        self.steps = cfg.walls_steps
        self.sharpen = cfg.walls_sharpen
        if DIRS % 4:
            raise ValueError("the march gathers 4 directions at a time")
        theta = torch.arange(DIRS, dtype=torch.float64) * (2 * math.pi / DIRS)
        cos, sin = torch.cos(theta), -torch.sin(theta)  # plan y points down
        cos = torch.where(cos.abs() < 1e-9, 0.0, cos)
        sin = torch.where(sin.abs() < 1e-9, 0.0, sin)
        t = torch.arange(1, self.steps + 1, dtype=torch.float64)
        pad = self.steps + 1
        side = fine + 2 * pad
        dx = torch.floor(t[None] * cos[:, None]).long()  # [k, steps]
        dy = torch.floor(t[None] * sin[:, None]).long()
        self.pad, self.side = pad, side
        self.register_buffer("ray_offsets", (dy * side + dx), persistent=False)  # [k, steps]
        c = torch.arange(g) * self.f + self.f // 2 + pad  # fine index of the cell right/below each centre
        base = (c[:, None] * side + c[None, :]).reshape(-1)  # [g*g]
        self.register_buffer("ray_bases", base, persistent=False)

    def logits(self, plan: torch.Tensor) -> torch.Tensor:
        """[B, 2, fine, fine]: wall logit, window-if-wall logit."""
        return self.net(plan)

    def forward(self, plan: torch.Tensor) -> torch.Tensor:
        """[B, g*g, 2*DIRS]: per token cell, the log expected distance (token
        cells) to the first wall along each direction, then P(it is a window)."""
        return self.march(self.logits(plan))

    def march(self, lo: torch.Tensor, sharpen: float | None = None) -> torch.Tensor:
        """The rays ([B, g*g, 2*DIRS], as forward) of wall map logits lo
        [B, 2, fine, fine], the wall logit scaled by sharpen (default walls_sharpen)."""
        b = lo.shape[0]
        sharpen = self.sharpen if sharpen is None else sharpen
        # sharpened: a soft wall (p ~ 0.6) lets a fraction of every ray through it, and
        # lengthens the marched distance; logits x 3 gave ranks as good as the true map's
        wall = torch.sigmoid(sharpen * lo[:, 0]) * 0.999
        window = torch.sigmoid(lo[:, 1])
        edge = math.log(1e-3)
        p = self.pad
        log_pass = F.pad(torch.log1p(-wall), (p, p, p, p), value=edge).reshape(b, -1)
        win = F.pad(window, (p, p, p, p), value=0.0).reshape(b, -1)
        depth, p_win = [], []
        group = 4  # directions per Gather: its indices [4, steps, g*g] are computed when the
        # stage runs (above the exporter's constant-folding size, so they are no constant in the file)
        for k0 in range(0, DIRS, group):
            idx = (self.ray_offsets[k0:k0 + group, :, None] + self.ray_bases[None, None, :]).reshape(-1)
            d = idx.numel() // (self.steps * self.g * self.g)
            taps = torch.index_select(log_pass, 1, idx).reshape(b, d, self.steps, -1)  # ONNX Gather
            passed = torch.exp(torch.cumsum(taps, dim=2))  # T_m
            before = torch.cat([torch.ones_like(passed[:, :, :1]), passed[:, :, :-1]], dim=2)
            hit_win = torch.index_select(win, 1, idx).reshape(b, d, self.steps, -1)
            depth.append((0.5 * self.f + passed.sum(dim=2)) * (1.0 / self.f))  # [b, d, g*g]
            p_win.append(((before - passed) * hit_win).sum(dim=2))
        rays = torch.cat([torch.log(torch.cat(depth, dim=1)), torch.cat(p_win, dim=1)], dim=1)
        return rays.transpose(1, 2)  # [b, g*g, 2k]


class FloorplanWithWalls(nn.Module):
    """The floorplan stage of a model with PlanWalls: the encoder's tokens
    with the marched rays appended, [B, g*g, dim + 2*DIRS]."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.tokens = make_encoder(cfg.floorplan, context=True)
        self.walls = PlanWalls(cfg)

    def forward(self, plan: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.tokens(plan), self.walls(plan)], dim=2)


class DecoderLayer(nn.Module):
    """Pre-LN decoder layer: the query attends to image tokens, then to
    floorplan tokens, then an FFN."""

    def __init__(self, dim: int, heads: int, dropout: float):
        super().__init__()
        self.ln_img = nn.LayerNorm(dim)
        self.att_img = Attention(dim, heads, dropout)
        self.ln_plan = nn.LayerNorm(dim)
        self.att_plan = Attention(dim, heads, dropout)
        self.ln_ffn = nn.LayerNorm(dim)
        self.ffn = Mlp(dim, 4.0, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, q: torch.Tensor, img: torch.Tensor, plan: torch.Tensor, repeat: int = 1) -> torch.Tensor:
        """repeat (training only): plan holds each distinct floorplan once and
        `repeat` consecutive query rows share it (no copies of its tokens).
        Both attentions are the folded form (Attention.forward_folded): one
        query never pays for projecting thousands of tokens."""
        q = q + self.drop(self.att_img.forward_folded(self.ln_img(q), img))
        q = q + self.drop(self.att_plan.forward_folded(self.ln_plan(q), plan, group=repeat))
        return q + self.drop(self.ffn(self.ln_ffn(q)))


class HeadingHead(nn.Module):
    """Per-cell yaw-bin logits from the plan around each cell and the view's
    layout (cfg.heading_channels > 0).

    The view: the image tokens as their grid, a stride-2 3x3 block and a
    linear map of the whole (flattened, so each place in the view has its
    own weights: what is left, ahead, right) to a vector. The plan: its
    tokens through a stride-2 3x3 block (half the token grid's resolution;
    it depends on the floorplan alone, so the service's per-floorplan
    fusion plans, `--fold-floorplans`, would constant-fold it),
    FiLM-modulated by the view vector, then 3x3 blocks of growing dilation
    (cfg.heading_dilations: (1, 2, 4) span about 30 token cells across) and
    a 1x1 conv to the yaw bins. Each logit is repeated over the
    2x2 token cells it covers (a broadcast and a reshape, no Resize). Its
    output conv starts at zero, so a fusion it is added to answers as before.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c, hc = cfg.dim, cfg.heading_channels
        if cfg.floorplan.grid % 2 or cfg.image.grid % 2:
            raise ValueError("the heading head halves the token grids: they must be even")
        self.dim, self.gi = c, cfg.image.grid
        self.view = conv_bn(c, 64, stride=2)
        self.view_fc = nn.Linear(64 * (cfg.image.grid // 2) ** 2, cfg.heading_view)
        self.film = nn.Linear(cfg.heading_view, 2 * hc)
        self.plan = conv_bn(c, hc, stride=2)
        self.blocks = nn.Sequential(*(conv_bn(hc, hc, dilation=d) for d in cfg.heading_dilations))
        self.out = nn.Conv2d(hc, cfg.yaw_bins, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, img: torch.Tensor, plan_grid: torch.Tensor, repeat: int = 1) -> torch.Tensor:
        """img [n, Ki, c], plan_grid [p, c, g, g] (n = p * repeat) -> [n, yaw_bins, g, g]."""
        n, p = img.shape[0], plan_grid.shape[0]
        v = self.view(img.transpose(1, 2).reshape(n, self.dim, self.gi, self.gi))
        v = F.relu(self.view_fc(v.reshape(n, -1)))
        gamma, beta = self.film(v).chunk(2, dim=1)
        x = self.plan(plan_grid)  # [p, hc, g/2, g/2]
        x = x[:, None].expand(p, repeat, *x.shape[1:]).reshape(n, *x.shape[1:])
        x = self.out(self.blocks(x * (1.0 + gamma[:, :, None, None]) + beta[:, :, None, None]))
        k, h = x.shape[1], x.shape[2]
        return x[:, :, :, None, :, None].expand(n, k, h, 2, h, 2).reshape(n, k, 2 * h, 2 * h)


class Fusion(nn.Module):
    """One learnable query fused with image and floorplan tokens, then the
    position and orientation heads.

    Matching: the fused query is projected into one vector per orientation
    hypothesis (`yaw_bins` directions in the floorplan frame), and each is
    scored against every floorplan token: s[k, cell] = <W_k q, token(cell)>,
    i.e. "does what the camera sees match what one would see from this cell
    looking in direction k". The scores, their log-sum-exp over k, and the
    floorplan tokens modulated by the query (FiLM) feed 3x3 conv + BN + ReLU
    blocks at token-grid resolution.

    Position head, factorised: a cell logit (the match log-sum-exp, the
    semantic match below and a learned refinement) and, per cell, r*r sub-cell log-probabilities (a
    log-softmax over the cell's pixels); their sum, laid out at full
    floorplan resolution by a depth-to-space reshape, is the heatmap. So the
    heatmap's softmax is P(cell) x P(pixel | cell): the cell distribution is
    learned at token resolution, where the matching happens, and the
    upsampling is one matmul and a transpose (bilinear Resize dominated the
    per-frame cost in tract).

    Semantic match: the room type in view (a linear classifier on the mean
    image token, softmax over the world's room types plus "no room") and the
    room type under every floorplan token (a linear classifier per token)
    give log P(same type) per cell, an input of the conv blocks and a term of
    the cell logit. Both classifiers are supervised during training (the
    room-type losses), so "which rooms look like this view" is learned in a
    few hundred steps and the matching refines it within the room.

    Orientation head, per cell: a distribution over the yaw bins (the match
    scores refined by the conv blocks), its mean direction passed through
    tanh with a learned correction, and a concentration logit. The outputs
    are these per-cell values weighted by the position distribution over
    cells (so the yaw is the yaw at the peak), the vector normalised and the
    concentration through a sigmoid.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c, ch = cfg.dim, cfg.head_channels
        self.grid = cfg.floorplan.grid
        self.dim = cfg.dim
        self.r = cfg.floorplan.patch
        self.bins = cfg.yaw_bins
        self.query = nn.Parameter(torch.randn(1, 1, c) * 0.02)
        self.layers = nn.ModuleList(
            DecoderLayer(c, cfg.fusion_heads, cfg.dropout) for _ in range(cfg.fusion_layers))
        self.ln_out = nn.LayerNorm(c)
        self.plan_in = nn.Conv2d(c, ch, 1)
        self.film = nn.Linear(c, 2 * ch)
        self.bin_q = nn.Linear(c, self.bins * c)
        self.img_room = nn.Linear(c, cfg.room_classes)
        self.plan_room = nn.Linear(c, cfg.room_classes)
        k = self.bins
        blocks = [conv_bn(ch + k + 2, ch)] + [conv_bn(ch, ch) for _ in range(cfg.head_blocks - 1)]
        self.blocks = nn.Sequential(*blocks)
        self.cell_refine = nn.Conv2d(ch, 1, 1)
        self.heat = nn.Conv2d(ch, self.r * self.r, 1)
        # the orientation heads read x, plus (cfg.yaw_context) a wider view of
        # the plan around each cell: dilated 3x3 blocks over a few channels
        self.yaw_ctx = None
        ych = ch
        if cfg.yaw_context:
            cc = cfg.yaw_context_channels
            self.yaw_ctx = nn.Sequential(conv_bn(ch, cc, k=1), *(conv_bn(cc, cc, dilation=d) for d in cfg.yaw_context))
            ych = ch + cc
        self.yaw_refine = nn.Conv2d(ych, k, 1)
        self.heading = HeadingHead(cfg) if cfg.heading_channels else None
        self.sharpen = cfg.orientation_sharpen
        # training only (train --yaw-keeps-position): the yaw's losses do not reweight the
        # cells whose directions the answer averages (they still reach the shared trunk);
        # the function is the same
        self.detach_orientation_weights = False
        self.dir_refine = nn.Conv2d(ych, 2, 1) if cfg.dir_refine else None
        # the concentration logit per cell: a 1x1 conv on the head's features, or (cfg.dir_refine
        # False) a learned map of the length of the cell's direction (how peaked its yaw bins are):
        # kappa_a * |d| + kappa_b, starting near kappa 0.2 at |d| = 0.05 and 2.5 at 0.5 (the readout's
        # validation frames: median yaw errors 94 and 38 deg there). Two plain parameters, each
        # used by one op, so that the exported graph keeps them as initializers (from_bundle)
        self.kappa_head = nn.Conv2d(ych, 1, 1) if cfg.dir_refine else None
        self.kappa_a = None if cfg.dir_refine else nn.Parameter(torch.tensor([6.0]))
        self.kappa_b = None if cfg.dir_refine else nn.Parameter(torch.tensor([-6.1]))
        self.geometric = cfg.geometric
        if cfg.geometric:
            self._init_geometric(cfg)
        theta = torch.arange(k, dtype=torch.float32) * (2 * math.pi / k)
        self.register_buffer("bin_dirs", torch.stack([torch.cos(theta), torch.sin(theta)], dim=1))  # [k, 2]
        # priors: uniform sub-cell positions, a vague yaw (kappa ~ 1),
        # refinements starting at zero
        for m in (self.cell_refine, self.heat, self.yaw_refine) + ((self.dir_refine,) if cfg.dir_refine else ()):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)
        if self.kappa_head is not None:
            nn.init.constant_(self.kappa_head.bias, math.log(1.0 / (cfg.kappa_scale - 1.0)))
        # a pixel probability of ~1 % before training (focal loss practice):
        # match ~ log(yaw_bins), sub-cell log-probabilities ~ -log(r*r)
        nn.init.constant_(self.cell_refine.bias, -4.6 - math.log(k) + math.log(self.r * self.r))

    def _init_geometric(self, cfg: ModelConfig):
        """The heads of the geometric match (see geometric_match)."""
        c, k = cfg.dim, self.bins
        # geometric match (see forward): per floorplan cell and ray direction
        # the log distance to the first wall in cells and a window logit;
        # the meters-to-cells scale; per frame the same along the view rays
        if k != DIRS:
            raise ValueError(f"yaw_bins must equal the {DIRS} ray directions of the geometric match")
        v = len(VIEW_OFFSETS)
        gi = cfg.image.grid
        self.march = cfg.geo_plan == "march"
        if cfg.geo_plan not in ("conv", "march", "walls"):
            raise ValueError(f"geo_plan must be 'conv', 'march' or 'walls', not {cfg.geo_plan!r}")
        self.walls = cfg.geo_plan == "walls"  # the plan rays come with the floorplan tokens
        if self.march:
            self._init_march(cfg)
        elif not self.walls:
            self.geo_plan = nn.Conv2d(c, 2 * k, 1)
        self.geo_scale = nn.Linear(c, 1)
        # per image column, its tokens top to bottom (where the wall meets the
        # floor is what tells the distance), then all columns left to right
        self.geo_column = nn.Linear(c * gi, cfg.geo_column)
        self.geo_view = nn.Sequential(nn.Linear(cfg.geo_column * gi, cfg.geo_hidden), nn.GELU(),
                                      nn.Linear(cfg.geo_hidden, 2 * v))
        self.geo_weight = nn.Parameter(torch.tensor([0.5, 0.5]))  # softplus -> per-ray cost weights
        if not (self.march or self.walls):
            nn.init.constant_(self.geo_plan.bias[:k], math.log(8.0))
            nn.init.constant_(self.geo_plan.bias[k:], -2.0)
        nn.init.constant_(self.geo_scale.bias, math.log(3.0))
        nn.init.constant_(self.geo_view[2].bias[:v], math.log(2.5))
        nn.init.constant_(self.geo_view[2].bias[v:], -2.0)
        # plan direction of yaw bin j seen at view offset o: bin (j + o) mod k;
        # ray_band[j, i] = 1 there, ray_pick maps the view rays onto those (j, i)
        band = torch.zeros(k, k)
        pick = torch.zeros(v, k, k)
        for o_i, o in enumerate(VIEW_OFFSETS):
            for j in range(k):
                band[j, (j + o) % k] = 1.0
                pick[o_i, j, (j + o) % k] = 1.0
        self.register_buffer("ray_band", band, persistent=False)
        self.register_buffer("ray_pick", pick.reshape(v, k * k), persistent=False)

    def _init_march(self, cfg: ModelConfig):
        """A wall / window logit per cell, and for every cell, direction and
        step (1 cell apart, out to geo_march_cells) the flat index of the
        cell the ray is in (g*g: outside the plan, which counts as a wall)."""
        g, k, steps = cfg.floorplan.grid, self.bins, cfg.geo_march_cells
        self.geo_wall = nn.Conv2d(cfg.dim, 2, 1)
        nn.init.constant_(self.geo_wall.bias, -2.0)
        theta = torch.arange(k, dtype=torch.float64) * (2 * math.pi / k)
        t = torch.arange(1, steps + 1, dtype=torch.float64)
        rows, cols = torch.meshgrid(torch.arange(g, dtype=torch.float64), torch.arange(g, dtype=torch.float64),
                                    indexing="ij")
        x = cols.reshape(1, 1, -1) + t[None, :, None] * torch.cos(theta)[:, None, None]  # [k, steps, g*g]
        y = rows.reshape(1, 1, -1) - t[None, :, None] * torch.sin(theta)[:, None, None]
        ix, iy = torch.round(x).long(), torch.round(y).long()
        inside = (ix >= 0) & (iy >= 0) & (ix < g) & (iy < g)
        self.register_buffer("ray_cells", torch.where(inside, iy * g + ix, g * g).reshape(-1), persistent=False)

    def _march(self, plan_grid: torch.Tensor):
        """Per cell and direction: log expected distance (cells) to the first
        wall of the predicted wall map, and the logit of that wall being a
        window. The ray passes step m with probability T_m = prod_{i<=m}
        (1 - wall_i); E[distance] = 0.5 + sum_m T_m."""
        p, _, g, _ = plan_grid.shape
        k = self.bins
        logits = self.geo_wall(plan_grid).reshape(p, 2, g * g)
        wall = torch.sigmoid(logits[:, 0]) * 0.999
        window = torch.sigmoid(logits[:, 1])
        edge = torch.full((p, 1), math.log(1e-3), dtype=wall.dtype, device=wall.device)
        log_pass = torch.cat([torch.log1p(-wall), edge], dim=1)  # [p, g*g + 1]
        steps = self.ray_cells.numel() // (k * g * g)
        taps = log_pass[:, self.ray_cells].reshape(p, k, steps, g * g)
        passed = torch.exp(torch.cumsum(taps, dim=2))  # T_m
        depth = 0.5 + passed.sum(dim=2)  # [p, k, g*g]
        before = torch.cat([torch.ones_like(passed[:, :, :1]), passed[:, :, :-1]], dim=2)
        win = torch.cat([window, torch.zeros_like(window[:, :1])], dim=1)[:, self.ray_cells].reshape(p, k, steps, g * g)
        p_window = ((before - passed) * win).sum(dim=2).clamp(1e-4, 1 - 1e-4)
        return (torch.log(depth).reshape(p, k, g, g), torch.logit(p_window).reshape(p, k, g, g),
                logits)

    def forward(self, img: torch.Tensor, plan: torch.Tensor, per_cell: bool = False, repeat: int = 1):
        """repeat (training only): plan holds each distinct floorplan once and
        each is used by `repeat` consecutive rows of img."""
        n = img.shape[0]
        g, r, k = self.grid, self.r, self.bins
        rays = None
        if self.geometric and self.walls:  # [tokens | marched rays] (model.FloorplanWithWalls)
            plan, rays = plan[:, :, :self.dim], plan[:, :, self.dim:]
        p, _, c = plan.shape
        q = self.query.expand(n, -1, -1)
        for layer in self.layers:
            q = layer(q, img, plan, repeat)
        q = self.ln_out(q)[:, 0]  # [n, c]
        # the 1x1 conv on the token grid, applied to the tokens before they are
        # laid out as a grid (the transpose then moves head_channels, not dim)
        x = F.linear(plan, self.plan_in.weight[:, :, 0, 0], self.plan_in.bias)
        x = x.transpose(1, 2).reshape(p, -1, g, g)
        gamma, beta = self.film(q).chunk(2, dim=1)
        x = x[:, None].expand(p, repeat, *x.shape[1:]).reshape(n, *x.shape[1:])
        x = x * (1.0 + gamma[:, :, None, None]) + beta[:, :, None, None]
        v = self.bin_q(q).reshape(p, repeat * k, c)
        scores = (torch.matmul(v, plan.transpose(1, 2)) * (1.0 / math.sqrt(c))).reshape(n, k, g, g)
        # semantic match: P(the cell's room type = the room type in view)
        img_room = self.img_room(mean_rows(img))  # [n, T]
        plan_room = self.plan_room(plan)  # [p, g*g, T]
        p_img = softmax(img_room, dim=1).reshape(p, repeat, -1).transpose(1, 2)  # [p, T, repeat]
        same = torch.matmul(softmax(plan_room, dim=2), p_img)  # [p, g*g, repeat]
        sem = torch.log(same.transpose(1, 2).reshape(n, 1, g, g) + 1e-4)
        geo_out = {}
        if self.geometric:
            plan_grid = plan.transpose(1, 2).reshape(p, c, g, g)
            geo, geo_out = self.geometric_match(img, plan, plan_grid, repeat, rays)
            scores = scores + geo
        match = torch.logsumexp(scores, dim=1, keepdim=True)  # [n, 1, g, g]
        x = self.blocks(torch.cat([x, scores, match, sem], dim=1))
        cell = match + sem + self.cell_refine(x)  # [n, 1, g, g]
        # cell + log_softmax(h) over the r*r pixels, added as h + (cell - lse): one
        # broadcast add over [n, r*r, g*g] where cell + (h - lse) made two, which
        # tract ran as one slow chain (0.74 of the 16-channel stage's 7 ms)
        h = self.heat(x).reshape(n, r * r, g * g)
        sub = h + (cell.reshape(n, 1, g * g) - torch.logsumexp(h, dim=1, keepdim=True))  # [n, r*r, g*g]
        heat = sub.reshape(n, r, r, g, g).permute(0, 3, 1, 4, 2).reshape(n, 1, g * r, g * r)
        # per-cell orientation weights: softmax over cells of the cell logits (the position
        # distribution), sharpened towards the peak's cell by cfg.orientation_sharpen
        wl = cell.reshape(n, g * g)
        if self.detach_orientation_weights:
            wl = wl.detach()
        w = softmax(wl if self.sharpen == 1.0 else wl * self.sharpen, dim=1)[:, :, None]  # [n, g*g, 1]
        yx = x if self.yaw_ctx is None else torch.cat([x, self.yaw_ctx(x)], dim=1)
        yaw_logits = scores + self.yaw_refine(yx)
        if self.heading is not None:
            yaw_logits = yaw_logits + self.heading(img, plan.transpose(1, 2).reshape(p, c, g, g), repeat)
        yaw_logits = yaw_logits.reshape(n, k, g * g).transpose(1, 2)  # [n, g*g, k]
        mean_dir = torch.matmul(softmax(yaw_logits, dim=2), self.bin_dirs)  # [n, g*g, 2]
        if self.dir_refine is None:  # the bins' circular mean (cfg.dir_refine)
            d_cell = mean_dir
        else:
            d_cell = torch.tanh(mean_dir + self.dir_refine(yx).reshape(n, 2, g * g).transpose(1, 2))
        w_rows = w.transpose(1, 2)  # [n, 1, g*g]: sums over cells as matmuls (see mean_rows)
        d = torch.matmul(w_rows, d_cell)[:, 0]  # [n, 2]
        orientation = d / torch.sqrt((d * d).sum(dim=1, keepdim=True) + 1e-8)
        if self.kappa_head is not None:
            k_cell = self.kappa_head(yx).reshape(n, g * g)
            kappa = torch.sigmoid(torch.matmul(w_rows, k_cell[:, :, None])[:, 0])
        else:  # the same map of the lengths of each cell's direction and of the answer's
            kappa = torch.sigmoid(torch.sqrt((d * d).sum(dim=1, keepdim=True) + 1e-8) * self.kappa_a + self.kappa_b)
            k_cell = torch.sqrt((d_cell * d_cell).sum(dim=2) + 1e-8) * self.kappa_a + self.kappa_b if per_cell else None
        if per_cell:
            return heat, orientation, kappa, {"d": d, "d_cell": d_cell, "k_cell": k_cell, "yaw_logits": yaw_logits,
                                              "cell": cell, "match": match, "img_room": img_room,
                                              "plan_room": plan_room} | geo_out
        return heat, orientation, kappa

    def geometric_match(self, img, plan, plan_grid, repeat: int, rays=None):
        """Does the view's depth profile fit each floorplan cell and yaw bin?

        Plan side (per floorplan, from its tokens): for every cell and ray
        direction the log distance to the first wall, in cells, and whether
        that wall is a window, plus the floorplan's log cells per meter.
        View side (per frame, from each image column's tokens top to
        bottom, the columns in order): the same along the optical axis and
        a few directions to either side, in meters. For yaw bin j the view ray
        at offset o is compared with the plan's direction j + o:

            geo[j, cell] = -w_d sum_o (log d_view(o) + log s - log d_plan(j + o, cell))^2
                           -w_w sum_o (P_view(window, o) - P_plan(window, j + o, cell))^2

        Both sides are supervised by ray casts in the synthetic world
        (losses.geometry_losses); at run time they are only predicted.
        Returns (geo [n, k, g, g], outputs for the losses)."""
        n = img.shape[0]
        p, _, g, _ = plan_grid.shape
        k, v = self.bins, len(VIEW_OFFSETS)
        march = {}
        if self.walls:  # rays [p, g*g, 2k]: log depth, P(window)
            r = rays.transpose(1, 2).reshape(p, 2 * k, g, g)
            plan_depth, plan_win_p = r[:, :k], r[:, k:]
        elif self.march:
            plan_depth, plan_window, march["plan_wall"] = self._march(plan_grid)
            plan_win_p = torch.sigmoid(plan_window)
        else:
            gp = self.geo_plan(plan_grid)  # [p, 2k, g, g]
            plan_depth, plan_window = gp[:, :k], gp[:, k:]
            plan_win_p = torch.sigmoid(plan_window)
        log_scale = self.geo_scale(mean_rows(plan))  # [p, 1]
        gi = int(math.isqrt(img.shape[1]))
        # image columns in order: tokens [n, rows, cols, c] -> per column its rows' tokens
        cols = img.reshape(n, gi, gi, img.shape[2]).transpose(1, 2).reshape(n, gi, gi * img.shape[2])
        gv = self.geo_view(F.gelu(self.geo_column(cols)).reshape(n, -1))  # [n, 2v]
        view_depth, view_window = gv[:, :v], gv[:, v:]
        view_cells = (view_depth.reshape(p, repeat, v) + log_scale[:, :, None])  # [p, repeat, v]
        view_win = torch.sigmoid(view_window).reshape(p, repeat, v)
        wd, ww = F.softplus(self.geo_weight).unbind(0)
        geo = -(wd * self._sq_dist(plan_depth, view_cells) + ww * self._sq_dist(plan_win_p, view_win))
        geo = geo.reshape(n, k, g, g)
        out = {"log_scale": log_scale, "view_depth": view_depth, "view_window": view_window} | march
        if not self.walls:  # a plan side learned with the rest: supervised by the ray casts
            out |= {"plan_depth": plan_depth, "plan_window": plan_window}
        return geo, out

    def _sq_dist(self, plan_rays: torch.Tensor, view_rays: torch.Tensor) -> torch.Tensor:
        """sum_o (plan[j + o, cell] - view[o])^2 for plan_rays [p, k, g, g] and
        view_rays [p, repeat, v] -> [p, repeat, k, g*g], without gathering
        rays per cell: with B[j, i] = 1 where i = j + o for some offset o, and
        C[j, i] = view[o] there (0 elsewhere),

            sum_o plan[j+o]^2 = (B @ plan^2)[j],   sum_o plan[j+o] view[o] = (C @ plan)[j],

        two [k, k] x [k, cells] matmuls per frame."""
        p, k, g, _ = plan_rays.shape
        rays = plan_rays.reshape(p, 1, k, g * g)
        plan_sq = torch.matmul(self.ray_band, rays * rays)  # [p, 1, k, g*g]
        c = torch.matmul(view_rays, self.ray_pick).reshape(p, -1, k, k)  # [p, repeat, k, k]
        cross = torch.matmul(c, rays)  # [p, repeat, k, g*g]
        view_sq = (view_rays * view_rays).sum(dim=2)[:, :, None, None]  # [p, repeat, 1, 1]
        return plan_sq - 2.0 * cross + view_sq


class SequenceAggregator(nn.Module):
    """Alternating temporal (per token position, over the frames) and spatial
    (over a frame's tokens) attention; returns the last frame's enriched
    tokens.

    Only the last frame's tokens go on, so only they are queried: in the
    temporal layer each of its tokens attends over the same token position
    in all frames (itself included), and the spatial layer then runs on that
    one frame. The earlier frames are read, never rewritten, which makes a
    7-frame call cost about one frame's spatial layer plus a cheap temporal
    read instead of seven spatial layers (a SEQUENCE frame should cost little
    more than a SINGLE one).

    No relative poses are known, so frames carry no order embedding except a
    marker on the frame being localized (the last one). Residual branches
    start at zero, so an untrained aggregator passes the last frame through.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c = cfg.dim
        self.target = nn.Parameter(torch.zeros(1, 1, 1, c))
        self.max_frames = cfg.max_frames
        self.spatial = nn.ModuleList(
            SelfBlock(c, cfg.aggregator_heads, cfg.aggregator_mlp_ratio, cfg.dropout, zero_out=True)
            for _ in range(cfg.aggregator_layers))
        self.temporal = nn.ModuleList(
            SelfBlock(c, cfg.aggregator_heads, cfg.aggregator_mlp_ratio, cfg.dropout, zero_out=True)
            for _ in range(cfg.aggregator_layers))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        b, m, k, c = frames.shape
        past = frames[:, :-1]  # [b, m-1, k, c]
        last = frames[:, -1] + self.target[:, 0]  # [b, k, c]
        for sp, tp in zip(self.spatial, self.temporal):
            seq = torch.cat([past, last[:, None]], dim=1).transpose(1, 2).reshape(b * k, m, c)
            last = tp.forward_query(last.reshape(b * k, 1, c), seq, cap=self.max_frames).reshape(b, k, c)
            last = sp(last)
        return last


class PooledAggregator(nn.Module):
    """The sequence aggregator written for a frame's cost: every frame is
    pooled into a few summary tokens (`aggregator_summaries` learned
    attention poolings over its tokens), and the last frame's tokens attend
    to the summaries of all frames (its own included), then an MLP; both
    residual, so an untrained aggregator passes the last frame through.

    What it reads of the past is what the frames show, not where (no
    relative poses are known, and the same token position of two frames of
    a walk looks at different things), which is also what the spatial +
    temporal aggregator (`SequenceAggregator`) could use of them; here the
    cost is a few matmuls of the last frame's tokens against at most
    max_frames x summaries memory rows, where that one ran a spatial
    self-attention over the last frame's tokens and a read over the frames
    per token position. Summaries carry a learned embedding per pooling and
    a marker on the last frame's (no order embedding otherwise).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c, s = cfg.dim, cfg.aggregator_summaries
        self.max_frames = cfg.max_frames
        self.summaries = s
        self.pool = nn.Linear(c, s)  # one pooling score per token and summary
        self.slot = nn.Parameter(torch.zeros(1, 1, s, c))
        self.target = nn.Parameter(torch.zeros(1, 1, 1, c))
        self.ln_q = nn.LayerNorm(c)
        self.ln_m = nn.LayerNorm(c)
        self.attn = Attention(c, cfg.aggregator_heads, cfg.dropout, zero_out=True)
        # aggregator_mlp_ratio 0: no MLP after the read (half the stage's
        # cost in tract, for the last frame's 256 tokens)
        self.ln2 = nn.LayerNorm(c) if cfg.aggregator_mlp_ratio > 0 else None
        self.mlp = Mlp(c, cfg.aggregator_mlp_ratio, cfg.dropout, zero_out=True) if self.ln2 is not None else None
        self.drop = nn.Dropout(cfg.dropout)
        nn.init.normal_(self.slot, std=0.02)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.read(frames[:, -1], self.summarize(frames))

    def summarize(self, frames: torch.Tensor) -> torch.Tensor:
        """Each frame's summary tokens [b, m, s, c] from its tokens [b, m, k, c]:
        a frame's depend on that frame alone, so a session keeps them (the
        exported `sequence_summaries` stage) instead of the frame's tokens."""
        # pooling weights over each frame's tokens: [b, m, s, k]
        w = softmax(self.pool(frames).transpose(2, 3), dim=-1)
        return torch.matmul(w, frames) + self.slot

    def read(self, last: torch.Tensor, summ: torch.Tensor) -> torch.Tensor:
        """The localized frame's tokens [b, k, c] after reading every frame's
        summaries [b, m, s, c] (its own last, oldest first)."""
        b, m, s, c = summ.shape
        # the last frame's marker added through a one-hot over the frames, not
        # a slice and concat (which tract pushed up through the pooling
        # product, copying six frames' tokens)
        last_one = (torch.arange(m, device=summ.device) == m - 1).to(summ.dtype)[None, :, None, None]
        memory = self.ln_m((summ + last_one * self.target).reshape(b, m * s, c))
        x = last + self.drop(self.attn(self.ln_q(last), memory, cap=self.max_frames * s))
        if self.mlp is None:
            return x
        return x + self.drop(self.mlp(self.ln2(x)))

    @torch.no_grad()
    def fold_norms(self) -> None:
        """For export, as SelfBlock.fold_norms: each LayerNorm's scale and
        shift moved into the linear layers it feeds."""
        pairs = [("ln_q", (self.attn.q,)), ("ln_m", (self.attn.k, self.attn.v))]
        if self.mlp is not None:
            pairs.append(("ln2", (self.mlp.fc1,)))
        fold_layer_norms(self, pairs)


def make_aggregator(cfg: ModelConfig) -> nn.Module:
    if cfg.aggregator_kind == "attention":
        return SequenceAggregator(cfg)
    if cfg.aggregator_kind == "pooled":
        return PooledAggregator(cfg)
    raise ValueError(f"unknown aggregator kind {cfg.aggregator_kind!r}")


class SLoFT(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.floorplan.dim != cfg.dim or cfg.image.dim != cfg.dim:
            raise ValueError("encoder dims must equal the fusion dim")
        self.cfg = cfg
        self.floorplan_encoder = FloorplanWithWalls(cfg) if cfg.plan_walls \
            else make_encoder(cfg.floorplan, context=True)
        self.image_encoder = make_encoder(cfg.image, context=False)
        self.aggregator = make_aggregator(cfg)
        self.fusion = Fusion(cfg)

    def forward(self, image: torch.Tensor, floorplan: torch.Tensor):
        """image [N,3,Si,Si] against one floorplan [1,3,Sf,Sf] (or N of them)."""
        img = self.image_encoder(image)
        plan = self.floorplan_encoder(floorplan)
        return self.fusion(img, plan.expand(img.shape[0], -1, -1))


def count_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())
