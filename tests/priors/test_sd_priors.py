"""SD vector and raster priors on the real Pittsburgh network: raster against vector, palette, order."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import shapely

from priorkit.config import EgoWindow
from priorkit.geometry.projection import av2_city_crs
from priorkit.priors.base import Pose
from priorkit.priors.sd_raster import draw_sd_raster, encode_png, line_thickness_px
from priorkit.priors.sd_vector import EgoSegments, frame_segments, sd_coverage, sd_vector_prior, window_corners_world
from priorkit.render import decode_image
from priorkit.schemas import SD_DRAW_ORDER, SD_PALETTE_RGB, SDClass
from priorkit.sources.osm import project_roads, read_osm_roads

ROOT = Path(__file__).parents[2]
sys.path.insert(0, str(ROOT / "tests" / "data"))
from drive import drive_poses  # noqa: E402

WINDOW = EgoWindow()
CRS = av2_city_crs("PIT")


@pytest.fixture(scope="module")
def network():
    return project_roads(read_osm_roads(ROOT / "examples/pittsburgh/data/pittsburgh.osm.pbf"), CRS)


@pytest.fixture(scope="module")
def frames(network):
    poses = drive_poses(network, 2000, spacing_m=3.0, seed=7)[::100]
    offsets, chunks = network.query_windows(window_corners_world(WINDOW, poses[:, 0], poses[:, 1], poses[:, 2]))
    out = []
    for i, (x, y, yaw) in enumerate(poses):
        pose = Pose(i, 0, float(x), float(y), float(yaw), 0.0, 0.0)
        out.append(frame_segments(network, chunks[offsets[i] : offsets[i + 1]], pose))
    return out


def test_every_drawn_pixel_lies_within_the_line_width_of_a_road_of_its_class(frames):
    res = WINDOW.resolution_m
    half_width_m = line_thickness_px(WINDOW, 1.5) / 2 * res
    centres = WINDOW.pixel_centres_ego()
    checked = 0
    for segs in frames:
        canvas = draw_sd_raster(segs, WINDOW, line_width_m=1.5)
        for cls in range(8):
            mask = (canvas == SD_PALETTE_RGB[cls]).all(axis=-1)
            if not mask.any():
                continue
            sel = segs.sd_class == cls
            lines = shapely.linestrings(np.stack([segs.p0[sel], segs.p1[sel]], axis=1))
            union = shapely.union_all(lines)
            d = shapely.distance(shapely.points(centres[mask]), union)
            # cv2's thick lines: within half the width, plus half a pixel diagonal of rasterisation
            assert d.max() <= half_width_m + res * 0.75, (cls, d.max())
            checked += int(mask.sum())
    assert checked > 10_000


def test_raster_uses_exactly_the_palette_and_covers_the_roads(frames):
    palette = {tuple(c) for c in SD_PALETTE_RGB} | {(0, 0, 0)}
    for segs in frames:
        canvas = draw_sd_raster(segs, WINDOW, line_width_m=1.5)
        colours = {tuple(c) for c in canvas.reshape(-1, 3).tolist()}
        assert colours <= palette  # no anti-aliasing: no blended colour anywhere
        # Every point on a road inside the window lies on a drawn pixel.
        t = np.linspace(0, 1, 7)[None, :, None]
        pts = (segs.p0[:, None] + t * (segs.p1 - segs.p0)[:, None]).reshape(-1, 2)
        inside = (np.abs(pts[:, 0]) < 29.9) & (np.abs(pts[:, 1]) < 14.9)
        uv = np.round(WINDOW.ego_to_pixel(pts[inside])).astype(int)
        assert (canvas[uv[:, 1], uv[:, 0]].sum(axis=-1) > 0).all()


def test_antialias_option_blends_and_png_round_trips(frames):
    segs = max(frames, key=lambda s: len(s.p0))
    aa = draw_sd_raster(segs, WINDOW, 1.5, antialias=True)
    palette = {tuple(c) for c in SD_PALETTE_RGB} | {(0, 0, 0)}
    assert {tuple(c) for c in aa.reshape(-1, 3).tolist()} - palette
    sharp = draw_sd_raster(segs, WINDOW, 1.5)
    np.testing.assert_array_equal(decode_image(encode_png(sharp)), sharp)


def test_major_classes_are_drawn_over_minor_ones():
    # A residential street crossing a primary road at the ego: the crossing pixel is primary's.
    segs = EgoSegments(
        p0=np.array([[-20.0, 0.0], [0.0, -10.0]]),
        p1=np.array([[20.0, 0.0], [0.0, 10.0]]),
        segment_id=np.array([0, 10]),
        parent=np.array([0, 1]),
        sd_class=np.array([SDClass.PRIMARY, SDClass.RESIDENTIAL], np.int8),
    )
    canvas = draw_sd_raster(segs, WINDOW, 1.5)
    assert tuple(canvas[100, 50]) == SD_PALETTE_RGB[SDClass.PRIMARY]
    assert SD_DRAW_ORDER.index(SDClass.HIGHWAY) == 7 and SD_DRAW_ORDER.index(SDClass.OTHER) == 0
    # Swap the order of the input: the result does not change.
    swapped = EgoSegments(segs.p0[::-1], segs.p1[::-1], segs.segment_id[::-1], segs.parent[::-1], segs.sd_class[::-1])
    np.testing.assert_array_equal(draw_sd_raster(swapped, WINDOW, 1.5), canvas)


def test_line_width_is_set_in_metres():
    segs = EgoSegments(np.array([[-20.0, 0.0]]), np.array([[20.0, 0.0]]), np.array([0]), np.array([0]),
                       np.array([SDClass.SERVICE], np.int8))
    for width_m, px in ((0.3, 1), (0.9, 3), (1.5, 5), (2.1, 7), (3.3, 11), (3.0, 11)):
        assert line_thickness_px(WINDOW, width_m) == px
        canvas = draw_sd_raster(segs, WINDOW, width_m)
        drawn_cols = np.flatnonzero(canvas[100].sum(axis=-1) > 0)  # row 100 = x in [-0.3, 0)
        assert len(drawn_cols) == px, (width_m, len(drawn_cols))
        # symmetric about the road (y = 0 lies between columns 49 and 50)
        assert drawn_cols.min() + drawn_cols.max() in (98, 99, 100)


def test_vector_prior_matches_shapely_clip_of_the_same_roads(frames, network):
    box = shapely.box(-30, -15, 30, 15)
    for segs in frames:
        prior = sd_vector_prior(segs, WINDOW, network.sd_class)
        assert prior.points.shape[1:] == (11, 2) and prior.points.dtype == np.float32
        lines = shapely.linestrings(np.stack([segs.p0, segs.p1], axis=1))
        ref = float(shapely.length(shapely.intersection(lines, box)).sum())
        # resampling shortens corners only: the resampled length is at most the clipped length
        got = float(np.linalg.norm(np.diff(prior.points.astype(np.float64), axis=1), axis=-1).sum())
        assert got <= ref + 1e-3
        assert np.all(np.abs(prior.points[..., 0]) <= 30 + 1e-4) and np.all(np.abs(prior.points[..., 1]) <= 15 + 1e-4)


def test_coverage_is_the_extract_bounds(network):
    bounds = (-80.0, 40.44, -79.99, 40.45)
    lon = np.array([-79.995, -79.995, -79.9901])
    lat = np.array([40.445, 40.4401, 40.445])
    x, y = CRS.to_metric(lon, lat)
    inside = sd_coverage(bounds, WINDOW, CRS, x, y, np.zeros(3))
    # centre well inside; 11 m from the southern edge (window reaches 15-34 m); 8 m from the eastern edge
    assert inside.tolist() == [True, False, False]


def test_batched_extraction_equals_frame_by_frame(network):
    from priorkit.priors.sd_vector import batch_segments, sd_vector_priors

    poses = drive_poses(network, 3000, spacing_m=2.0, seed=5)[::37]
    x, y, yaw = poses[:, 0], poses[:, 1], poses[:, 2]
    offsets, chunks = network.query_windows(window_corners_world(WINDOW, x, y, yaw))
    positions = np.array([5, 0, 3, 4, 9, 12, 30, 31, 2])  # any order, any subset
    batch = batch_segments(network, offsets, chunks, positions, x, y, yaw)
    together = sd_vector_priors(batch, WINDOW, network.sd_class)
    for k, i in enumerate(positions):
        pose = Pose(int(i), 0, float(x[i]), float(y[i]), float(yaw[i]), 0.0, 0.0)
        one = frame_segments(network, chunks[offsets[i] : offsets[i + 1]], pose)
        alone = sd_vector_prior(one, WINDOW, network.sd_class)
        np.testing.assert_allclose(together[k].points, alone.points, atol=1e-4)
        np.testing.assert_array_equal(together[k].classes, alone.classes)
        np.testing.assert_allclose(batch.of_frame(k).p0, one.p0, atol=1e-9)


def test_palette_png_decodes_to_the_rgb_raster_with_opencv_and_pillow(frames):
    import io

    from PIL import Image

    from priorkit.priors.sd_raster import encode_sd_raster

    for segs in frames[:5]:
        rgb = draw_sd_raster(segs, WINDOW, 1.5)
        png = encode_sd_raster(segs, WINDOW, 1.5)
        np.testing.assert_array_equal(decode_image(png), rgb)
        np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(png.data)).convert("RGB")), rgb)
    aa = encode_sd_raster(frames[0], WINDOW, 1.5, antialias=True)
    np.testing.assert_array_equal(decode_image(aa), draw_sd_raster(frames[0], WINDOW, 1.5, antialias=True))


def test_a_road_just_outside_the_window_paints_its_edge(tmp_path):
    """A road 0.45 m beyond the left edge is not in the vector prior, but its half width is in the raster."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from priorkit import extract, load_config
    from priorkit.geometry.projection import transverse_mercator_crs
    from priorkit.shards.summary import find_frame

    lat0, lon0 = 40.44, -80.0
    crs = transverse_mercator_crs(lat0, lon0)  # the GPS log's own CRS: centred on its (only) fix
    lon, lat = crs.to_lonlat(np.array([-100.0, 100.0]), np.array([15.45, 15.45]))  # 0.45 m outside: column -2
    nodes = "".join(f'<node id="{i + 1}" version="1" lat="{float(la)!r}" lon="{float(lo)!r}"/>' for i, (lo, la) in enumerate(zip(lon, lat)))
    (tmp_path / "road.osm").write_text(
        '<?xml version="1.0"?><osm version="0.6"><bounds minlat="40.43" minlon="-80.01" maxlat="40.45" maxlon="-79.99"/>'
        + nodes + '<way id="1" version="1"><nd ref="1"/><nd ref="2"/><tag k="highway" v="tertiary"/></way></osm>'
    )
    # Heading 90° (east) at the CRS centre is yaw 0: forward +x east, left +y north.
    pq.write_table(pa.table({"timestamp_ns": [0], "lat": [lat0], "lon": [lon0], "heading_deg": [90.0]}), tmp_path / "fix.parquet")
    (tmp_path / "run.toml").write_text('[frames]\nsource = "gps"\nlogs = ["fix.parquet"]\n[sd]\nosm = "road.osm"\n')
    assert extract(load_config(tmp_path / "run.toml"), tmp_path / "out").ok
    record, _ = find_frame(tmp_path / "out", 0)
    assert record.sd.count == 0
    raster = decode_image(record.sd_raster)
    cols = np.flatnonzero((raster == SD_PALETTE_RGB[SDClass.TERTIARY]).all(axis=-1).any(axis=0))
    assert cols.tolist() == [0]  # the 5 px band centred on column -2 reaches column 0 only
    assert (raster[:, 0] == SD_PALETTE_RGB[SDClass.TERTIARY]).all()
