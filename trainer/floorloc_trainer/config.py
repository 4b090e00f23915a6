"""Model configurations: one code path, two sizes.

`paper` is the configuration of the SLoFT paper (DINOv2-base-like ViT-B/14 with
registers, floorplan 518, image 630). `tiny` is small enough to train on two
CPU cores and to answer a frame in a few milliseconds in tract.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields


@dataclass(frozen=True)
class EncoderConfig:
    kind: str  # "vit" or "cnn"
    size: int  # square input side in pixels
    patch: int  # stride from input pixels to one token
    dim: int
    # ViT only
    depth: int = 0
    heads: int = 0
    registers: int = 0
    mlp_ratio: float = 4.0
    # CNN only: channels of each stride-2 stage; the token stride is 2**len(widths)
    widths: tuple[int, ...] = ()
    blocks: tuple[int, ...] = ()  # residual blocks per CNN stage
    # CNN floorplan only, a room-context stage (plan_rooms.py): "" none;
    # "spread" (model.RoomSpread) features spread room_steps times from cell
    # to cell of the token grid through a learned passability (walls stop
    # them); "attn" (model.GridAttention) two self-attention blocks over the
    # stride-8 grid
    room_context: str = ""
    room_steps: int = 24
    # CNN only: pre-LN self-attention blocks over the output tokens (before the final
    # LayerNorm), each token then sees the whole view; residual branches start at zero, so
    # blocks added to a trained encoder leave its function as it was (from_bundle.grow)
    attn_blocks: int = 0
    attn_heads: int = 4

    @property
    def grid(self) -> int:
        return self.size // self.patch

    @property
    def tokens(self) -> int:
        return self.grid * self.grid


@dataclass(frozen=True)
class ModelConfig:
    name: str
    floorplan: EncoderConfig
    image: EncoderConfig
    dim: int  # token dim shared by both encoders and the fusion decoder
    fusion_layers: int
    fusion_heads: int
    head_channels: int  # channels of the 2D position head
    head_blocks: int  # 3x3 conv + BN + ReLU blocks at token-grid resolution
    aggregator_layers: int  # pairs of (spatial, temporal) self-attention layers
    aggregator_heads: int
    aggregator_mlp_ratio: float
    # "attention": alternating temporal and spatial self-attention (model.SequenceAggregator;
    # bundles up to 0.5.0); "pooled": every frame pooled into aggregator_summaries tokens,
    # which the last frame's tokens attend to (model.PooledAggregator)
    aggregator_kind: str = "attention"
    aggregator_summaries: int = 4
    yaw_bins: int = 12  # orientation hypotheses per floorplan cell (geometric: = geometry.DIRS)
    # the geometric match (model.Fusion.geometric_match): an experiment, see trainer/README.md
    geometric: bool = False
    # plan side of the geometric match: "conv" (a 1x1 head per cell) or "march" (a predicted
    # wall map marched along each direction, geo_march_cells cells of 1 cell steps),
    # or "walls": marched rays of a separately trained wall map at walls_fine cells a side,
    # computed in the floorplan stage (model.PlanWalls) and appended to its tokens
    geo_plan: str = "conv"
    geo_march_cells: int = 48
    walls_fine: int = 96
    walls_steps: int = 96  # fine cells a ray marches (96 = 48 token cells for tiny)
    walls_width: int = 32
    walls_sharpen: float = 3.0  # the wall logits are scaled by this before the march
    # dilations of 3x3 conv blocks (yaw_context_channels wide) that only the
    # orientation heads read: each cell's yaw then sees 1 + 2 sum(d) cells of the grid across
    yaw_context: tuple[int, ...] = ()
    yaw_context_channels: int = 16
    # the heading head (model.HeadingHead; 0 = none): plan tokens at half the token grid's
    # resolution, heading_channels wide, modulated by a vector read from the image tokens'
    # layout, then 3x3 blocks of these dilations; per-cell yaw-bin logits added to the match's
    heading_channels: int = 0
    heading_dilations: tuple[int, ...] = (1, 2, 4)
    heading_view: int = 256  # width of the view vector that modulates the plan features
    # the yaw and kappa outputs are the per-cell values weighted by softmax(orientation_sharpen x
    # cell logits): 1 = the position distribution itself; larger moves them to the peak's cell (a
    # spread or two-room distribution otherwise averages headings of places the camera is not)
    orientation_sharpen: float = 1.0
    # a learned per-cell direction added to the yaw bins' mean direction, through tanh (bundles up to
    # 0.9.x). Trained beside the (|d|-1)^2 term it grew into a per-cell bias that hid the bins'
    # heading; False: each cell's direction is the bins' mean direction itself (its length says
    # how peaked they are), that term is dropped (losses.loss_weights), and the concentration is an
    # affine map of that length (model.Fusion.kappa_a, kappa_b) in place of a 1x1 conv
    dir_refine: bool = True
    # name of the generated data (pools, room maps) this configuration trains on:
    # configurations with the same input sizes share it ("" = name)
    data: str = ""
    # the plan input size the pools' rasters are drawn for (1-3x it a side; 0 = floorplan.size):
    # a configuration with a larger plan input trains and is evaluated on the same rasters and
    # frames as the one it grew from, each plan preprocessed again at its own size (data.replan)
    raster_size: int = 0

    @property
    def plan_walls(self) -> bool:
        """The floorplan stage marches a wall net (model.PlanWalls) and appends its rays."""
        return self.geometric and self.geo_plan == "walls"

    @property
    def data_name(self) -> str:
        return self.data or self.name

    @property
    def raster_base(self) -> int:
        return self.raster_size or self.floorplan.size

    def at_plan_size(self, size: int) -> "ModelConfig":
        """This configuration with the floorplan input at `size` pixels a side,
        on the same rasters (raster_size 0 where they are the input's own)."""
        from dataclasses import replace

        rasters = self.raster_base
        return replace(self, floorplan=replace(self.floorplan, size=size),
                       raster_size=0 if rasters == size else rasters)
    geo_hidden: int = 128  # hidden width of the view-side depth head
    geo_column: int = 48  # per-image-column features of the view-side depth head
    room_classes: int = 10  # the synthetic world's 9 room types + "no room"
    dropout: float = 0.1
    max_frames: int = 7
    kappa_scale: float = 64.0
    kappa_offset: float = 0.01
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    def to_dict(self) -> dict:
        return asdict(self)


def from_dict(d: dict) -> ModelConfig:
    """The inverse of ModelConfig.to_dict (a manifest's `config`); fields a
    dict lacks take their defaults, so older manifests read as they were."""
    def tuples(cls, values: dict):
        names = {f.name for f in fields(cls)}
        return {k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k in names}

    kw = tuples(ModelConfig, d)
    kw["floorplan"] = EncoderConfig(**tuples(EncoderConfig, d["floorplan"]))
    kw["image"] = EncoderConfig(**tuples(EncoderConfig, d["image"]))
    return ModelConfig(**kw)


def paper() -> ModelConfig:
    vit = dict(kind="vit", patch=14, dim=768, depth=12, heads=12, registers=4)
    return ModelConfig(
        name="sloft-paper",
        floorplan=EncoderConfig(size=518, **vit),
        image=EncoderConfig(size=630, **vit),
        dim=768,
        fusion_layers=2,
        fusion_heads=12,
        head_channels=256,
        head_blocks=2,
        aggregator_layers=1,
        aggregator_heads=12,
        aggregator_mlp_ratio=2.0,
    )


def tiny() -> ModelConfig:
    return ModelConfig(
        name="sloft-tiny",
        floorplan=EncoderConfig(kind="cnn", size=192, patch=4, dim=96, widths=(24, 48), blocks=(1, 1)),
        image=EncoderConfig(kind="cnn", size=128, patch=8, dim=96, widths=(24, 48, 64), blocks=(0, 1, 1)),
        dim=96,
        fusion_layers=2,
        fusion_heads=4,
        head_channels=32,
        head_blocks=2,
        aggregator_layers=1,
        aggregator_heads=4,
        aggregator_mlp_ratio=2.0,
    )


def tiny_pooled() -> ModelConfig:
    """`tiny` with the pooled sequence aggregator (model.PooledAggregator):
    the shape of the shipped sloft-tiny bundle from 0.6.0, whose aggregator
    was trained against 0.5.0's frozen stages (retrain_aggregator.py). Same
    name and data as `tiny`."""
    from dataclasses import replace

    return replace(tiny(), aggregator_kind="pooled")


def tiny_pooled_h16() -> ModelConfig:
    """`tiny-pooled` with a position head of 16 channels instead of 32: its
    two 3x3 blocks at 48x48 are most of the fusion stage in tract (5.7 of
    12 ms; 30 -> 16 and 16 -> 16 channels cost a third of 46 -> 32 and
    32 -> 32). The same encoders and aggregator, so a bundle's fusion can be
    retrained to it alone (retrain_fusion --config)."""
    from dataclasses import replace

    return replace(tiny_pooled(), head_channels=16)


def tiny_geo() -> ModelConfig:
    """`tiny` with the geometric match (36 yaw bins = its ray directions)."""
    from dataclasses import replace

    return replace(tiny(), name="sloft-tiny-geo", data="sloft-tiny", yaw_bins=36, geometric=True)


def tiny_geo_march() -> ModelConfig:
    """`tiny-geo` whose plan side marches a predicted wall map."""
    from dataclasses import replace

    return replace(tiny_geo(), name="sloft-tiny-geo-march", geo_plan="march")


def tiny_walls() -> ModelConfig:
    """`tiny-geo` whose plan side is PlanWalls: a wall map read off the plan
    image by its own small network, marched in the floorplan stage."""
    from dataclasses import replace

    return replace(tiny_geo(), name="sloft-tiny-walls", geo_plan="walls")


def tiny_yaw_readout() -> ModelConfig:
    """`tiny-pooled-h16` whose yaw is read off its yaw bins: no per-cell
    direction refinement (dir_refine), and the cells weighted towards the
    peak's (orientation_sharpen 2). On 0.9.1's weights, the validation
    frames within 1 m of the truth had their yaw within 30 deg 15.9 % of the
    time as 0.9.1 reads it (the refinement, cells weighted by the position
    distribution), 40.2 % without the refinement and 46.7 % with the cells
    sharpened too. Same stages otherwise, so
    retrain_fusion --config can move a bundle's fusion to it."""
    from dataclasses import replace

    return replace(tiny_pooled_h16(), dir_refine=False, orientation_sharpen=2.0)


def tiny_light_aggregator() -> ModelConfig:
    """`tiny-yaw-readout` (0.10.0's stages) whose pooled sequence aggregator
    has no MLP after its read (aggregator_mlp_ratio 0): the MLP over the
    last frame's 256 tokens was half the stage's cost in tract, and 0.10.0
    with its MLP's output dropped lost 1 point of sequence R@1m (within the
    noise) before any retraining. Bundle 0.11.0 (`retrain_aggregator
    --mlp-ratio 0 --init-from-bundle`); the other stages are 0.10.0's."""
    from dataclasses import replace

    return replace(tiny_yaw_readout(), aggregator_mlp_ratio=0.0)


def tiny_plan256() -> ModelConfig:
    """`tiny-yaw-readout` (0.10.0's stages) with the floorplan at 256 pixels a
    side instead of 192 (a 64x64 token grid): 0.10.0 finds the right room on
    the largest third of the test floors (5.5-8.2 px/m at 192) least often
    (R@1m 17 % against 41 % on the smallest third). Trained on 0.10.0's pools,
    the plans preprocessed again at 256 from the same rasters."""
    from dataclasses import replace

    t = tiny_yaw_readout()
    return replace(t, floorplan=replace(t.floorplan, size=256), raster_size=t.floorplan.size)


def tiny_view_attn() -> ModelConfig:
    """`tiny-yaw-readout` (0.10.0's stages) whose image encoder adds two
    self-attention blocks over its 16x16 tokens: 0.10.0's view tokens see
    about half the frame each (three stride-2 stages, two residual blocks),
    and on the largest test floors the peak lands in another room of the true
    room's type as often as in the true one. Grown from 0.10.0 with the
    blocks' residual branches at zero (from_bundle.grow): the same function
    at step 0."""
    from dataclasses import replace

    t = tiny_yaw_readout()
    return replace(t, image=replace(t.image, attn_blocks=2))


def tiny_heading() -> ModelConfig:
    """`tiny-pooled-h16` with the heading head (model.HeadingHead): a probe
    (probe_yaw --view tokens --plan tokens) found the heading in the frozen
    encoders' tokens, read as a crop of the plan tokens around the camera
    modulated by the image tokens' layout, where the match's per-bin vectors
    (one query vector against one cell's token) learned little; and its yaw is
    read off the bins near the peak's cell (`tiny-yaw-readout`). Same encoders
    and aggregator, so retrain_fusion can add it to a bundle's fusion."""
    from dataclasses import replace

    return replace(tiny_yaw_readout(), heading_channels=32)


def tiny_yaw_context() -> ModelConfig:
    """`tiny` whose orientation heads also read dilated blocks over the plan
    around each cell (the blocks span 31 cells across; tiny's own two 3x3 blocks 5)."""
    from dataclasses import replace

    return replace(tiny(), name="sloft-tiny-yawctx", data="sloft-tiny", yaw_context=(1, 2, 4, 8))


def tiny_rooms(kind: str):
    """`tiny` whose floorplan encoder adds a room-context stage (plan_rooms.py)."""
    from dataclasses import replace

    def make() -> ModelConfig:
        t = tiny()
        return replace(t, name=f"sloft-tiny-{kind}", data="sloft-tiny",
                       floorplan=replace(t.floorplan, room_context=kind))
    return make


CONFIGS = {"paper": paper, "tiny": tiny, "tiny-pooled": tiny_pooled, "tiny-pooled-h16": tiny_pooled_h16,
           "tiny-yaw-readout": tiny_yaw_readout, "tiny-light-aggregator": tiny_light_aggregator,
           "tiny-plan256": tiny_plan256,
           "tiny-view-attn": tiny_view_attn, "tiny-heading": tiny_heading,
           "tiny-geo": tiny_geo, "tiny-geo-march": tiny_geo_march,
           "tiny-walls": tiny_walls, "tiny-yawctx": tiny_yaw_context,
           "tiny-spread": tiny_rooms("spread"), "tiny-attn": tiny_rooms("attn")}


def name_of(cfg: ModelConfig) -> str | None:
    """The name under which CONFIGS makes exactly this configuration (a
    bundle's, read back from its manifest), or None."""
    return next((name for name, make in CONFIGS.items() if make() == cfg), None)


def get(name: str) -> ModelConfig:
    try:
        return CONFIGS[name]()
    except KeyError:
        raise SystemExit(f"unknown model config {name!r}; choose one of {sorted(CONFIGS)}") from None
