"""Floor plans: PNG format and its errors, procedural plans, world coordinates, density spline."""

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage
from scipy.interpolate import RectBivariateSpline

from cocol_dist.data.floorplan import (
    FloorPlan,
    FloorPlanError,
    density_function,
    generate_floorplan,
    grid_axes,
    load_floorplan,
    normalized_to_world,
    pixel_to_world,
    save_floorplan,
    world_to_normalized,
    world_to_pixel,
)


def write_png(path, pixels):
    Image.fromarray(np.asarray(pixels, dtype=np.uint8), mode="L").save(path)


@pytest.fixture(scope="module")
def plan():
    return generate_floorplan(seed=0)


# ---------------------------------------------------------------------------------------------- PNG


def test_png_round_trip_is_exact(tmp_path, plan):
    path = tmp_path / "plan.png"
    save_floorplan(plan, path)
    loaded = load_floorplan(path)
    assert loaded.dtype == np.float64 and loaded.shape == plan.shape
    np.testing.assert_array_equal(loaded, plan.occupancy)
    with Image.open(path) as img:  # the paper's format: 8-bit gray, 0 free, 255 wall
        assert img.mode == "L"
        assert set(np.unique(np.asarray(img))) == {0, 255}


def test_png_values_map_to_occupancy(tmp_path):
    pixels = np.zeros((8, 10), dtype=np.uint8)
    pixels[2, 3] = 255
    pixels[4, 5] = 200  # thresholded at 128: wall
    pixels[6, 7] = 100  # free
    write_png(tmp_path / "p.png", pixels)
    occ = load_floorplan(tmp_path / "p.png")
    assert occ[2, 3] == 1 and occ[4, 5] == 1 and occ[6, 7] == 0
    assert occ.sum() == 2
    with pytest.raises(FloorPlanError, match=r"p\.png.*neither 0"):
        load_floorplan(tmp_path / "p.png", strict=True)


def test_border_marks_all_four_sides(tmp_path):
    write_png(tmp_path / "free.png", np.zeros((20, 30)))
    occ = load_floorplan(tmp_path / "free.png", border_width=3)
    expected = np.ones((20, 30))
    expected[3:-3, 3:-3] = 0  # last row and column included, unlike the paper's [-bw:-1]
    np.testing.assert_array_equal(occ, expected)
    with pytest.raises(FloorPlanError, match="border_width"):
        load_floorplan(tmp_path / "free.png", border_width=10)


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.png"):
        load_floorplan(tmp_path / "missing.png")
    (tmp_path / "text.png").write_text("not a png")
    with pytest.raises(FloorPlanError, match=r"text\.png.*not an image"):
        load_floorplan(tmp_path / "text.png")
    write_png(tmp_path / "walls.png", np.full((10, 10), 255))
    with pytest.raises(FloorPlanError, match=r"walls\.png.*no free pixel"):
        load_floorplan(tmp_path / "walls.png")
    edge_only = np.full((20, 20), 255)
    edge_only[0, 0] = 0  # the only free pixel lies under the border
    write_png(tmp_path / "edge.png", edge_only)
    with pytest.raises(FloorPlanError, match=r"edge\.png.*no free pixel.*after a border of 2"):
        load_floorplan(tmp_path / "edge.png", border_width=2)


def test_save_rejects_non_binary(tmp_path):
    with pytest.raises(FloorPlanError, match=r"bad\.png.*only 0 and 1"):
        save_floorplan(np.full((5, 5), 0.5), tmp_path / "bad.png")
    save_floorplan(np.eye(5, dtype=bool), tmp_path / "bool.png")
    np.testing.assert_array_equal(load_floorplan(tmp_path / "bool.png"), np.eye(5))


# ------------------------------------------------------------------------------------ generated plans


def test_generated_plan_layout(plan):
    occ = plan.occupancy
    assert plan.shape == (400, 540) and isinstance(plan, FloorPlan)
    assert set(np.unique(occ)) == {0.0, 1.0}
    # outside and outer walls: the 12 px margin plus the 6 px wall is occupied on every side
    ring = np.ones_like(occ, dtype=bool)
    ring[18:-18, 18:-18] = False
    assert occ[ring].min() == 1.0
    assert len(plan.rooms) >= 8 and len(plan.corridors) >= 2 and len(plan.doors) >= len(plan.rooms)
    claimed = np.zeros(occ.shape, dtype=int)
    for r0, c0, r1, c1 in plan.rooms + plan.corridors:
        assert (occ[r0:r1, c0:c1] == 0).all()
        claimed[r0:r1, c0:c1] += 1
    assert claimed.max() == 1  # rooms and corridors are disjoint (walls between them)
    _, components = ndimage.label(occ == 0)
    assert components == 1
    assert 0.6 < plan.free_fraction < 0.9


@pytest.mark.parametrize("seed", range(8))
def test_generated_free_space_is_one_component(seed):
    plan = generate_floorplan(seed=seed)
    _, components = ndimage.label(plan.occupancy == 0)
    assert components == 1
    assert len(plan.rooms) >= 8


def test_generation_is_deterministic_per_seed(plan):
    again = generate_floorplan(seed=0)
    np.testing.assert_array_equal(again.occupancy, plan.occupancy)
    assert again.rooms == plan.rooms and again.doors == plan.doors
    assert not np.array_equal(generate_floorplan(seed=1).occupancy, plan.occupancy)


def test_generation_rejects_too_small_size():
    with pytest.raises(ValueError, match="too small"):
        generate_floorplan(size=(100, 120))


# ------------------------------------------------------------------------------ coordinates, density


def test_world_coordinates_follow_the_paper():
    shape = (1608, 2167)
    xs, ys = grid_axes(shape)
    assert xs[0] == -1083.5 and xs[-1] == 1083.5 and len(xs) == 2167
    assert ys[0] == -804 and ys[-1] == 804 and len(ys) == 1608
    np.testing.assert_allclose(pixel_to_world([[0, 0], [1607, 2166], [10, 20]], shape),
                               [[-1083.5, -804], [1083.5, 804], [xs[20], ys[10]]])
    pix = np.array([[3.25, 7.5], [1000.0, 2000.0]])
    np.testing.assert_allclose(world_to_pixel(pixel_to_world(pix, shape), shape), pix)
    np.testing.assert_allclose(normalized_to_world([[1, -1], [0.5, 0]], shape), [[1083.5, -804], [541.75, 0]])
    pts = np.array([[12.0, -30.0]])
    np.testing.assert_allclose(world_to_normalized(normalized_to_world(pts, shape), shape), pts)


def test_density_interpolates_the_grid(plan):
    f = density_function(plan)
    xs, ys = grid_axes(plan.shape)
    rows = np.arange(0, 400, 7)
    cols = np.arange(0, 540, 11)
    r, c = np.meshgrid(rows, cols, indexing="ij")
    np.testing.assert_allclose(f(xs[c], ys[r]), plan.occupancy[r, c], atol=1e-9)
    reference = RectBivariateSpline(xs, ys, plan.occupancy.T, kx=3, ky=3, s=0)
    x = np.random.default_rng(0).uniform(-270, 270, (4, 5))
    y = np.random.default_rng(1).uniform(-200, 200, (4, 5))
    out = f(x, y)
    assert out.shape == (4, 5)
    np.testing.assert_allclose(out, reference(x.ravel(), y.ravel(), grid=False).reshape(4, 5))
    np.testing.assert_allclose(f.at(np.stack([x, y], -1)), out)
