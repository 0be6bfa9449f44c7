"""The three released GMStereo configurations (UniMatch, ``task='stereo'``).

Each field mirrors a command-line option of the upstream evaluation scripts; the released
checkpoints only fit the configuration they were trained with.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from cmde.core.errors import ConfigError


@dataclass(frozen=True)
class GMStereoConfig:
    """Hyper-parameters of one GMStereo variant.

    ``attn_splits``, ``corr_radius`` and ``prop_radius`` hold one entry per scale, coarse to
    fine; a radius of -1 means global (whole row / whole image) instead of a local window.
    ``num_reg_refine = 0`` means no regression refinement (convex upsampling of the matching
    result instead).
    """

    num_scales: int
    upsample_factor: int
    attn_type: str
    attn_splits: tuple[int, ...]
    corr_radius: tuple[int, ...]
    prop_radius: tuple[int, ...]
    num_reg_refine: int = 0
    feature_channels: int = 128
    num_head: int = 1
    ffn_dim_expansion: int = 4
    num_transformer_layers: int = 6

    def __post_init__(self):
        if self.num_scales not in (1, 2):
            raise ValueError(f"GMStereo num_scales={self.num_scales}: expected 1 or 2")
        lengths = {len(self.attn_splits), len(self.corr_radius), len(self.prop_radius)}
        if lengths != {self.num_scales}:
            raise ValueError(
                f"GMStereo: attn_splits, corr_radius and prop_radius need one entry per scale "
                f"({self.num_scales}), got {self.attn_splits}, {self.corr_radius}, {self.prop_radius}"
            )
        if self.attn_type not in ("self_swin2d_cross_1d", "self_swin2d_cross_swin1d"):
            raise ValueError(
                f"GMStereo attn_type={self.attn_type!r}: expected 'self_swin2d_cross_1d' or 'self_swin2d_cross_swin1d'"
            )
        if self.num_head != 1:
            raise ValueError(f"GMStereo num_head={self.num_head}: only single-head attention exists upstream")

    @property
    def padding_factor(self) -> int:
        """Input H and W must be multiples of this: the coarsest feature map (1/8 for one scale,
        1/8 with 2 windows and 1/4 with 8 windows for two scales) must split into whole windows."""
        coarsest = self.upsample_factor * 2 ** (self.num_scales - 1)
        finest = self.upsample_factor
        return max(coarsest * self.attn_splits[0], finest * self.attn_splits[-1])

    @property
    def reg_refine(self) -> bool:
        return self.num_reg_refine > 0

    def as_dict(self) -> dict:
        return asdict(self)


CONFIGS: dict[str, GMStereoConfig] = {
    "scale1": GMStereoConfig(
        num_scales=1,
        upsample_factor=8,
        attn_type="self_swin2d_cross_1d",
        attn_splits=(2,),
        corr_radius=(-1,),
        prop_radius=(-1,),
    ),
    "scale2": GMStereoConfig(
        num_scales=2,
        upsample_factor=4,
        attn_type="self_swin2d_cross_swin1d",
        attn_splits=(2, 8),
        corr_radius=(-1, 4),
        prop_radius=(-1, 1),
    ),
    "scale2-regrefine3": GMStereoConfig(
        num_scales=2,
        upsample_factor=4,
        attn_type="self_swin2d_cross_swin1d",
        attn_splits=(2, 8),
        corr_radius=(-1, 4),
        prop_radius=(-1, 1),
        num_reg_refine=3,
    ),
}


def get_config(name: str | GMStereoConfig) -> tuple[str, GMStereoConfig]:
    """``(name, config)`` for a released name or an explicit :class:`GMStereoConfig`."""
    if isinstance(name, GMStereoConfig):
        known = [k for k, v in CONFIGS.items() if v == name]
        return (known[0] if known else "custom"), name
    if name not in CONFIGS:
        raise ConfigError(f"GMStereo config {name!r}: expected one of {sorted(CONFIGS)}")
    return name, CONFIGS[name]
