"""The seeded world: ground truth, placement rules, true-scale sprites, config validation."""
import math

import numpy as np
import pytest

from services.shared.camera_config import WorldConfig
from services.shared.world import DISTRACTOR_KINDS, POSES, generate_world


@pytest.fixture(scope="module")
def world():
    return generate_world(WorldConfig(size_m=(70.0, 60.0), origin_m=(-10.0, -10.0),
                                      scatter_area_m=(0.0, 0.0, 50.0, 40.0), n_persons=9,
                                      n_distractors=9, trees_per_ha=25.0, seed=11,
                                      min_object_spacing_m=3.0))


def test_ground_texture_covers_world_at_resolution(world):
    cfg = world.cfg
    assert world.ground.shape == (round(60 / 0.05), round(70 / 0.05), 3)
    assert world.ground.dtype == np.uint8
    # world -> texel affine: SW corner texel centre and NE corner texel centre
    t = world.world_to_texture()
    sw = t @ [cfg.origin_m[0] + 0.025, cfg.origin_m[1] + 0.025, 1]
    ne = t @ [cfg.origin_m[0] + 70 - 0.025, cfg.origin_m[1] + 60 - 0.025, 1]
    assert np.allclose(sw[:2], [0, 1199]) and np.allclose(ne[:2], [1399, 0])
    # not a flat colour: structure at several scales
    assert world.ground.std() > 5
    assert len(world.trees) > 0


def test_ground_truth_respects_config(world):
    gt = world.ground_truth()
    assert len(gt["persons"]) == 9 and len(gt["distractors"]) == 9
    pts = [(p["x"], p["y"]) for p in gt["persons"] + gt["distractors"]]
    for x, y in pts:
        assert 0 <= x <= 50 and 0 <= y <= 40
    for i, a in enumerate(pts):
        for b in pts[i + 1:]:
            assert math.dist(a, b) >= 3.0
    for p in gt["persons"]:
        assert p["pose"] in POSES
        for t in world.trees:
            assert math.hypot(p["x"] - t.x, p["y"] - t.y) > t.crown_radius_m
    assert {d["kind"] for d in gt["distractors"]} <= set(DISTRACTOR_KINDS)


def test_persons_have_true_size(world):
    world_ = generate_world(WorldConfig(size_m=(20.0, 20.0), origin_m=(-10.0, -10.0),
                                        scatter_area_m=(-5.0, -5.0, 5.0, 5.0), n_persons=0,
                                        n_distractors=0, seed=2))
    extents = {}
    for pose in POSES:
        world_.clear_objects()
        world_.add_person(0.0, 0.0, pose, heading_rad=0.0)  # facing east: length along x
        obj = world_.objects[0]
        pts = np.concatenate([ly.hull_world() for ly in obj.layers if not ly.is_shadow])
        extents[pose] = (np.ptp(pts[:, 0]), np.ptp(pts[:, 1]), pts[:, 2].max())
        shadow = [ly for ly in obj.layers if ly.is_shadow]
        assert len(shadow) == 1 and shadow[0].height_m == 0.0
    along, across, top = extents["standing"]
    assert 0.2 <= along <= 0.4 and 0.4 <= across <= 0.65 and 1.5 <= top <= 1.9
    along, across, top = extents["lying"]
    assert 1.5 <= along <= 1.9 and 0.4 <= across <= 0.9 and top < 0.4
    along, across, top = extents["sitting"]
    assert 0.6 <= along <= 1.0 and 0.35 <= across <= 0.7 and 0.7 <= top <= 1.1


def test_object_appearance_is_seeded(world):
    a = world.objects[0].layers[-1].mips[0]
    w2 = generate_world(world.cfg)
    assert np.array_equal(a, w2.objects[0].layers[-1].mips[0])


def test_bad_world_config_is_rejected():
    with pytest.raises(ValueError, match="scatter_area_m"):
        WorldConfig(scatter_area_m=(10, 0, 0, 10))
    with pytest.raises(ValueError, match="Mpx"):
        WorldConfig(size_m=(3000.0, 3000.0), ground_resolution_m=0.05)
    with pytest.raises(ValueError, match="cannot place"):
        generate_world(WorldConfig(size_m=(20.0, 20.0), origin_m=(0.0, 0.0),
                                   scatter_area_m=(0.0, 0.0, 5.0, 5.0), n_persons=50,
                                   min_object_spacing_m=4.0, trees_per_ha=0.0))
    w = generate_world(WorldConfig(size_m=(20.0, 20.0), origin_m=(0.0, 0.0), n_persons=0,
                                   n_distractors=0, scatter_area_m=(0, 0, 20, 20)))
    with pytest.raises(ValueError, match="pose"):
        w.add_person(1.0, 1.0, "flying")
    with pytest.raises(ValueError, match="distractor kind"):
        w.add_distractor(1.0, 1.0, "car")
    with pytest.raises(ValueError, match="finite"):
        w.add_person(float("nan"), 1.0)


@pytest.mark.parametrize("terrain", ["meadow", "dry", "heath"])
def test_terrains_render_and_oblique_boxes_stay_in_image(terrain):
    from services.shared.camera import CameraRenderer, level_pose
    from services.shared.camera_config import CameraConfig
    cfg = WorldConfig(size_m=(30.0, 30.0), origin_m=(-15.0, -15.0), scatter_area_m=(-10, -10, 10, 10),
                      n_persons=2, n_distractors=2, terrain=terrain, seed=4, min_object_spacing_m=2.0,
                      sun_elevation_deg=25.0)
    w = generate_world(cfg)
    assert w.palette["name"] == terrain
    mean_bgr = w.ground.reshape(-1, 3).mean(axis=0)
    assert 20 < mean_bgr.mean() < 220
    # oblique mount at 25 m: renders, boxes stay inside the image
    cam = CameraConfig(mount_pitch_deg=45.0)
    frame = CameraRenderer(cam, w).render(*level_pose(0.0, -20.0, 25.0, yaw=math.pi / 2))
    for b in frame.boxes:
        x0, y0, x1, y1 = b.box_xyxy_px
        assert -0.5 <= x0 < x1 <= 1279.5 and -0.5 <= y0 < y1 <= 719.5 and 0 < b.visible_fraction <= 1
    assert frame.image.std() > 3
