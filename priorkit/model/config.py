"""Configuration of the UMPE model: the BEV grid it works on and its hyper-parameters.

Two frozen dataclasses:

- :class:`BevGrid` says where the host's BEV grid lies in the metric frame the polylines are expressed in
  (which direction rows and columns run, the grid's size, resolution and centre). The default is the
  priorkit canvas (DESIGN.md): ego frame, x forward, y left, 200 rows x 100 columns at 0.3 m/px, row 0 at
  x = +30 m (forward is up), column 0 at y = +15 m (left is left), tokens flattened row-major.
  :mod:`priorkit.model.bev_layout` builds the grid of other hosts (MapTR on nuScenes).
- :class:`UMPEConfig` holds every hyper-parameter (C = 256, heads, layers, P = 11, classes, epsilon,
  SE(2) bounds, regulariser weights, ...). ``UMPEConfig.small()`` gives a fast configuration for tests.

The model builds its inputs only from the batch dict; the canvas comes from priorkit's one ``EgoWindow``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from priorkit.config import EgoWindow

#: SD classes, in the order of the UMPE release (DESIGN.md "SD classes").
SD_CLASSES: tuple[str, ...] = (
    "highway",
    "primary",
    "secondary",
    "tertiary",
    "residential",
    "service",
    "pedestrian",
    "other",
)
#: Map-element classes shared by the HD prior and the ground truth.
MAP_CLASSES: tuple[str, ...] = ("divider", "ped_crossing", "boundary")
#: Order of the four priors in ``batch["present"]``.
PRIOR_ORDER: tuple[str, ...] = ("hd", "sd", "satellite", "sd_raster")
#: Normalisations of the raster backbone (``UMPEConfig.raster_norm``); none uses batch statistics.
RASTER_NORMS: tuple[str, ...] = ("group", "frozen_bn")


def _is_unit_axis(axis: tuple[float, float]) -> bool:
    return abs(math.hypot(axis[0], axis[1]) - 1.0) < 1e-6


@dataclass(frozen=True)
class BevGrid:
    """Where a BEV grid of ``height`` x ``width`` cells lies in the polylines' metric frame.

    Attributes:
        height: number of rows H.
        width: number of columns W.
        resolution_m: metres per cell (square cells).
        row_axis: unit vector, in the metric frame, pointing in the direction of increasing row index.
            priorkit canvas: ``(-1, 0)`` (row 0 is forward, x = +30 m).
        col_axis: unit vector pointing in the direction of increasing column index.
            priorkit canvas: ``(0, -1)`` (column 0 is left, y = +15 m).
        center_m: metric coordinates (m) of the grid's centre (the corner shared by the four middle cells).

    Cell (r, c) has its centre at ``center_m + ((r + 0.5) - H/2)·res·row_axis + ((c + 0.5) - W/2)·res·col_axis``.
    BEV tokens flatten the grid row-major: token ``r * W + c``.
    """

    height: int = 200
    width: int = 100
    resolution_m: float = 0.3
    row_axis: tuple[float, float] = (-1.0, 0.0)
    col_axis: tuple[float, float] = (0.0, -1.0)
    center_m: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if self.height < 1 or self.width < 1:
            raise ValueError(f"BevGrid needs a positive size, got {self.height} x {self.width}")
        if not self.resolution_m > 0:
            raise ValueError(f"BevGrid.resolution_m must be > 0, got {self.resolution_m}")
        if not (_is_unit_axis(self.row_axis) and _is_unit_axis(self.col_axis)):
            raise ValueError(f"BevGrid axes must be unit vectors, got {self.row_axis}, {self.col_axis}")
        dot = self.row_axis[0] * self.col_axis[0] + self.row_axis[1] * self.col_axis[1]
        if abs(dot) > 1e-6:
            raise ValueError(f"BevGrid axes must be orthogonal, got {self.row_axis}, {self.col_axis}")

    @property
    def num_tokens(self) -> int:
        """H·W, the number of BEV tokens."""
        return self.height * self.width

    @property
    def half_extent_m(self) -> tuple[float, float]:
        """Half the grid's extent (m) along rows and along columns."""
        return (0.5 * self.height * self.resolution_m, 0.5 * self.width * self.resolution_m)

    def cell_center_m(self, row: float, col: float) -> tuple[float, float]:
        """Metric coordinates (m) of the centre of cell (row, col) (fractional indices allowed)."""
        dr = (row + 0.5 - 0.5 * self.height) * self.resolution_m
        dc = (col + 0.5 - 0.5 * self.width) * self.resolution_m
        return (
            self.center_m[0] + dr * self.row_axis[0] + dc * self.col_axis[0],
            self.center_m[1] + dr * self.row_axis[1] + dc * self.col_axis[1],
        )

    def metric_to_cell(self, x_m: float, y_m: float) -> tuple[float, float]:
        """(row, col) as fractional indices whose cell centre is the metric point (x_m, y_m)."""
        px, py = x_m - self.center_m[0], y_m - self.center_m[1]
        along_row = px * self.row_axis[0] + py * self.row_axis[1]
        along_col = px * self.col_axis[0] + py * self.col_axis[1]
        return (
            along_row / self.resolution_m + 0.5 * self.height - 0.5,
            along_col / self.resolution_m + 0.5 * self.width - 0.5,
        )


    @classmethod
    def from_window(cls, window: EgoWindow) -> "BevGrid":
        """The canvas of a priorkit :class:`~priorkit.config.EgoWindow`: forward up, left left, ego centred."""
        return cls(height=window.height_px, width=window.width_px, resolution_m=window.resolution_m)


#: The priorkit canvas of the default window (DESIGN.md): 200 x 100 at 0.3 m/px, forward up, left left.
PRIORKIT_CANVAS = BevGrid.from_window(EgoWindow())


@dataclass(frozen=True)
class UMPEConfig:
    """Hyper-parameters of UMPE. Defaults reproduce the paper's setting (C = 256 on a 200 x 100 BEV).

    Attributes:
        channels: C, the BEV token width (also the polyline token width).
        grid: the host's BEV grid (default: the priorkit canvas).
        points_per_polyline: P, points per resampled polyline.
        num_sd_classes: SD classes (8); the category one-hot is these followed by the map classes.
        num_map_classes: map-element classes (3): HD class c has one-hot index num_sd_classes + c.
        num_frequencies: K, sinusoidal frequencies per coordinate (4K features per point).
        min_wavelength_m / max_wavelength_m: the frequencies' wavelengths, geometrically spaced.
        encoder_layers: transformer encoder layers over polylines (6).
        heads: attention heads, in the polyline encoder and in the dual cross-attention.
        ffn_dim: feed-forward width of the polyline encoder; None = 1.25·C (see docs/model.md).
        dropout: dropout inside the polyline encoder.
        eps: lower bound of the confidence clamp and the epsilon of log(pi + eps) in the gates.
        vector_max_shift_m / vector_max_rot_rad: bounds of the vector SE(2) pre-alignment (tanh-bounded).
        raster_max_shift_m / raster_max_rot_rad: bounds of the raster SE(2) micro-alignment.
        lambda_t / lambda_r: weights of the SE(2) regulariser lambda_t·|T|^2 + lambda_r·dtheta^2.
        se2_hidden: hidden width of the SE(2) regressors; None = C / 2.
        gate_hidden: hidden width of the gating network; None = C / 4.
        raster_align_hidden: hidden width of the raster micro-alignment regressor; None = C / 4.
        film_dim: D, width of the learned raster source embedding.
        raster_output_stride: 32 (plain ResNet-18, the paper), 16 or 8 (last stages dilated instead of
            strided: same parameters, finer raster features, more compute).
        raster_norm: the ResNet-18's normalisation, chosen so that no frame's output depends on the other
            frames of its batch, in train mode too: ``"group"`` (GroupNorm, 32 groups: per-sample
            statistics, for training from scratch; the default) or ``"frozen_bn"`` (batch norm that always
            uses its stored statistics and never updates them, MapTR's ``norm_eval`` backbones: for
            ImageNet weights mapped onto ``raster_encoder.backbone``). Same parameter count either way.
    """

    channels: int = 256
    grid: BevGrid = field(default_factory=BevGrid)
    points_per_polyline: int = 11
    num_sd_classes: int = len(SD_CLASSES)
    num_map_classes: int = len(MAP_CLASSES)
    num_frequencies: int = 8
    min_wavelength_m: float = 1.0
    max_wavelength_m: float = 120.0
    encoder_layers: int = 6
    heads: int = 8
    ffn_dim: int | None = None
    dropout: float = 0.1
    eps: float = 1e-4
    vector_max_shift_m: float = 3.0
    vector_max_rot_rad: float = 0.1
    raster_max_shift_m: float = 2.0
    raster_max_rot_rad: float = 0.05
    lambda_t: float = 0.1
    lambda_r: float = 1.0
    se2_hidden: int | None = None
    gate_hidden: int | None = None
    raster_align_hidden: int | None = None
    film_dim: int = 64
    raster_output_stride: int = 32
    raster_norm: str = "group"

    def __post_init__(self) -> None:
        if self.channels < 1 or self.heads < 1 or self.channels % self.heads:
            raise ValueError(f"channels ({self.channels}) must be a positive multiple of heads ({self.heads})")
        if self.points_per_polyline < 2:
            raise ValueError(f"points_per_polyline must be >= 2, got {self.points_per_polyline}")
        if self.encoder_layers < 1 or self.num_frequencies < 1:
            raise ValueError("encoder_layers and num_frequencies must be >= 1")
        if not 0 < self.min_wavelength_m <= self.max_wavelength_m:
            raise ValueError("need 0 < min_wavelength_m <= max_wavelength_m")
        if not 0 < self.eps < 1:
            raise ValueError(f"eps must be in (0, 1), got {self.eps}")
        if self.raster_output_stride not in (8, 16, 32):
            raise ValueError(f"raster_output_stride must be 8, 16 or 32, got {self.raster_output_stride}")
        for name in ("vector_max_shift_m", "vector_max_rot_rad", "raster_max_shift_m", "raster_max_rot_rad"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.raster_norm not in RASTER_NORMS:
            raise ValueError(f"raster_norm must be one of {RASTER_NORMS}, got {self.raster_norm!r}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    @property
    def num_categories(self) -> int:
        """K_cat: SD classes followed by map-element classes (11)."""
        return self.num_sd_classes + self.num_map_classes

    @property
    def ffn_width(self) -> int:
        """Feed-forward width of the polyline encoder."""
        return self.ffn_dim if self.ffn_dim is not None else (5 * self.channels) // 4

    @property
    def se2_width(self) -> int:
        """Hidden width of the SE(2) regressors."""
        return self.se2_hidden if self.se2_hidden is not None else max(8, self.channels // 2)

    @property
    def gate_width(self) -> int:
        """Hidden width of the gating networks."""
        return self.gate_hidden if self.gate_hidden is not None else max(4, self.channels // 4)

    @property
    def raster_align_width(self) -> int:
        """Hidden width of the raster micro-alignment regressor."""
        return self.raster_align_hidden if self.raster_align_hidden is not None else max(8, self.channels // 4)

    @property
    def token_in_dim(self) -> int:
        """Width of a raw polyline token z_i: P·4K point features + K_cat + 2 source one-hot."""
        return self.points_per_polyline * 4 * self.num_frequencies + self.num_categories + 2

    def with_grid(self, grid: BevGrid) -> "UMPEConfig":
        """A copy on another BEV grid (e.g. a host layout from :mod:`priorkit.model.bev_layout`)."""
        return replace(self, grid=grid)

    @classmethod
    def small(cls, channels: int = 32, height: int = 20, width: int = 10, **overrides: object) -> "UMPEConfig":
        """A small, fast configuration for tests: C = 32, a 20 x 10 grid at 3 m/px covering the canvas."""
        res = EgoWindow().length_m / height
        grid = BevGrid(height=height, width=width, resolution_m=res)
        base: dict[str, object] = dict(channels=channels, grid=grid, heads=4, encoder_layers=2, dropout=0.0)
        base.update(overrides)
        return cls(**base)  # type: ignore[arg-type]
