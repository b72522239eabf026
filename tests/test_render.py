import numpy as np
import pybullet as pb
import pytest

from ipe.camera import NEAR, FAR, Camera, CameraDistribution, blocks_in_view, fixed_views, project, sample_camera
from ipe.render import TowerRenderer, decode_png, encode_png, field_labels
from ipe.scenes import experiment_specs, make_scene
from ipe.seeding import rng_for
from ipe.world import sample_tower


@pytest.fixture(scope="module")
def renderer():
    with TowerRenderer() as r:
        yield r


def test_matrices_are_pybullets():
    rng = rng_for("test", "matrices")
    for _ in range(20):
        cam = Camera(rng.uniform(8, 14), rng.uniform(0, 6.28), rng.uniform(1, 5), tuple(rng.normal(0, 1, 3)),
                     rng.normal(0, 5), rng.uniform(20, 60))
        view = pb.computeViewMatrix(cam.eye.tolist(), list(cam.target), cam.up().tolist())
        proj = pb.computeProjectionMatrixFOV(cam.fov_deg, 1.0, NEAR, FAR)
        ours_view, ours_proj = cam.pybullet_matrices()
        np.testing.assert_allclose(ours_view, view, atol=1e-5)
        np.testing.assert_allclose(ours_proj, proj, atol=1e-5)


def test_camera_distribution_matches_the_paper():
    rng = rng_for("test", "cameras")
    dist = CameraDistribution()
    bx, by = np.zeros(4), np.zeros(4)
    cams = [sample_camera(rng, bx, by, dist) for _ in range(2000)]
    r = np.array([c.r for c in cams]); th = np.array([c.theta for c in cams]); z = np.array([c.z for c in cams])
    roll = np.array([c.roll_deg for c in cams]); tgt = np.array([c.target for c in cams])
    assert r.mean() == pytest.approx(11, abs=0.03) and r.std() == pytest.approx(0.3, rel=0.1)
    assert th.min() >= 0 and th.max() <= np.pi / 2 and th.mean() == pytest.approx(np.pi / 4, abs=0.05)
    assert z.mean() == pytest.approx(3, abs=0.002) and z.std() == pytest.approx(0.01, rel=0.1)
    assert roll.std() == pytest.approx(2, rel=0.1)
    np.testing.assert_allclose(tgt.std(axis=0), 0.2, rtol=0.1)
    np.testing.assert_allclose(tgt.mean(axis=0), [0, 0, 2], atol=0.02)  # centre of a straight tower


def test_every_block_is_in_view_in_every_dataset(renderer):
    specs = experiment_specs(40, 40, 20, 40)
    cams = CameraDistribution()
    for spec in specs.values():
        for i in range(20):
            s = make_scene(spec, i, 7, cams, 0.29)
            cam = Camera.from_record(s)
            assert blocks_in_view(s["block_x"], s["block_y"], cam)
            # and the renderer agrees: every block has pixels, none touches the border
            _, mask = renderer.render(s["block_x"], s["block_y"], cam, 128, segmentation=True)
            assert mask.sum() > 50 and not (mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def test_projection_lands_on_the_rendered_blocks(renderer):
    rng = rng_for("test", "projection")
    bx, by = sample_tower(rng, 4, 0.29)
    cam = sample_camera(rng, bx, by, CameraDistribution())
    _, mask = renderer.render(bx, by, cam, 128, segmentation=True)
    centres = np.stack([bx, by, np.arange(4) + 0.5], axis=1)
    ndc = project(centres, cam)
    cols = ((ndc[:, 0] + 1) / 2 * 128).astype(int)
    rows = ((1 - ndc[:, 1]) / 2 * 128).astype(int)
    assert mask[rows, cols].all()


def test_fixed_views_are_45_degrees_apart():
    views = fixed_views(45.0)
    assert len(views) == 3
    np.testing.assert_allclose(np.degrees([v.theta for v in views]), [0, 45, 90])
    assert all(v.roll_deg == 0 for v in views)
    assert blocks_in_view(np.zeros(6), np.zeros(6), views[0])  # room for the vision's six-block hypotheses


def test_rendering_is_deterministic_and_png_roundtrips(renderer):
    spec = experiment_specs(10, 10, 10, 10)["test"]
    a = make_scene(spec, 3, 11, CameraDistribution(), 0.29)
    b = make_scene(spec, 3, 11, CameraDistribution(), 0.29)
    assert a == b
    img1 = renderer.render(a["block_x"], a["block_y"], Camera.from_record(a), 256)
    with TowerRenderer() as other:  # a fresh client draws the same pixels
        img2 = other.render(a["block_x"], a["block_y"], Camera.from_record(a), 256)
    np.testing.assert_array_equal(img1, img2)
    assert img1.shape == (256, 256, 3) and img1.dtype == np.uint8
    png = encode_png(img1)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_array_equal(decode_png(png), img1)
    assert Camera.from_record(a) == a["camera"]  # the record and the object describe one camera


def test_png_up_filter_wraps_modulo_256():
    """Noise makes every row differ from the one above, with both signs: the Up filter's byte arithmetic
    must wrap as PNG decoders undo it."""
    noise = rng_for("test", "png").integers(0, 256, size=(37, 53, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode_png(encode_png(noise)), noise)
    view = np.dstack([noise, np.full((37, 53), 255, np.uint8)])[..., :3]  # a strided RGB view, as from RGBA
    np.testing.assert_array_equal(decode_png(encode_png(view)), noise)


def test_blocks_are_saturated_and_background_is_grey(renderer):
    rng = rng_for("test", "colours")
    bx, by = sample_tower(rng, 4, 0.29)
    rgb, mask = renderer.render(bx, by, fixed_views()[0], 128, segmentation=True)
    sat = rgb.max(-1).astype(int) - rgb.min(-1)
    assert np.mean(sat[mask] > 60) > 0.97 and np.mean(sat[~mask] < 30) > 0.99


def _edge_band(labels: np.ndarray) -> np.ndarray:
    """Pixels with a neighbour (8-neighbourhood) of another field label: both sides of every edge."""
    pad = np.pad(labels, 1, mode="edge")
    h, w = labels.shape
    return np.any([pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] != labels for dy in (-1, 0, 1) for dx in (-1, 0, 1)],
                  axis=0)


@pytest.mark.parametrize("walls", [True, False])
def test_painted_field_matches_tinyrenderer_drawing_it(walls):
    """The field is painted, not drawn (ipe/render.py): against TinyRenderer drawing real field bodies,
    on stimulus cameras (free and Experiment 3's restricted ones) and the IPE's fixed views, only pixels
    on the field's edges may differ."""
    specs = experiment_specs(10, 10, 10, 10)
    painted, drawn = TowerRenderer(walls=walls), TowerRenderer(walls=walls, painted_field=False)
    with painted, drawn:
        labels_seen = set()
        for name in ("train", "boundary_vi3"):
            for i in range(6):
                s = make_scene(specs[name], i, 5, CameraDistribution(), 0.29)
                for cam, size in [(s["camera"], 256)] + [(v, 128) for v in fixed_views(45.0)]:
                    a = painted.render(s["block_x"], s["block_y"], cam, size)
                    b = drawn.render(s["block_x"], s["block_y"], cam, size)
                    diff = (a != b).any(axis=-1)
                    labels = field_labels(cam, size, size, walls)
                    assert diff.mean() < 0.01 and not (diff & ~_edge_band(labels)).any()
                    labels_seen |= set(np.unique(labels).tolist())
        assert {0, 1} <= labels_seen and (labels_seen > {0, 1}) == walls  # sky, floor, and walls when built


def test_painted_field_needs_the_camera_inside_it():
    outside = Camera(20.0, 0.3, 3.0, (0.0, 0.0, 2.0), 0.0, 32.0)
    with TowerRenderer() as r, pytest.raises(ValueError, match="camera"):
        r.render(np.zeros(4), np.zeros(4), outside, 64)
    with pytest.raises(ValueError, match="painted_field"):
        TowerRenderer(shadows=True, painted_field=True)
