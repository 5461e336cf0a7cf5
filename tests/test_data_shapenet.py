"""ShapeNetDataset and load_sample_dir over what the builder writes: ONet's preprocessed ShapeNet layout (Mescheder
et al., CVPR 2019; the im2mesh code's `data/fields.py` readers of points.npz, pointcloud.npz and img_choy2016)."""

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from PIL import Image
from scipy.spatial import cKDTree

from aonet.data import (
    SYNSETS,
    BuildSettings,
    ShapeNetDataset,
    build_synthetic,
    load_sample_dir,
    resolve_category,
)
from aonet.errors import AonetError

N_POINTS = 4000


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("shapenet") / "data"
    summary = build_synthetic(
        out,
        ["chair", "03636649"],
        3,
        settings=BuildSettings(seed=1, n_views=3, n_points=N_POINTS, n_surface=3000),
        progress=False,
    )
    assert summary.built == 6 and not summary.failed
    return out


def test_files_have_onet_keys_shapes_and_dtypes(root):
    meta = yaml.safe_load((root / "metadata.yaml").read_text())
    assert meta == {
        "03001627": {"id": "03001627", "name": "chair"},
        "03636649": {"id": "03636649", "name": "lamp"},
    }
    model = root / "03001627" / "chair_0000"
    pts = np.load(model / "points.npz")
    assert pts["points"].dtype == np.float16 and pts["points"].shape == (N_POINTS, 3)
    assert np.abs(pts["points"]).max() <= 0.55
    assert pts["occupancies"].dtype == np.uint8 and pts["occupancies"].shape == (N_POINTS // 8,)
    assert pts["loc"].shape == (3,) and pts["scale"].shape == ()
    pc = np.load(model / "pointcloud.npz")
    assert pc["points"].dtype == pc["normals"].dtype == np.float16
    assert pc["points"].shape == pc["normals"].shape == (3000, 3)
    assert {"loc", "scale"} <= set(pc.files)
    for i in range(3):
        with Image.open(model / "img_choy2016" / f"{i:03d}.jpg") as img:
            assert img.size == (137, 137) and img.mode == "RGB"
    cams = np.load(model / "img_choy2016" / "cameras.npz")
    assert cams["camera_mat_0"].shape == (3, 3) and cams["world_mat_2"].shape == (3, 4)
    splits = {s: (root / "03001627" / f"{s}.lst").read_text().split() for s in ("train", "val", "test")}
    assert sorted(sum(splits.values(), [])) == ["chair_0000", "chair_0001", "chair_0002"]


def test_items_match_the_interface(root):
    ds = ShapeNetDataset(
        root, "train", img_size=64, n_points=512, with_points_iou=True, with_pointcloud=True, with_camera=True
    )
    assert ds.categories == ["03001627", "03636649"]
    assert ds.category_names == {"03001627": "chair", "03636649": "lamp"}
    assert len(ds) == len(ds.models) == 2
    item = ds[0]
    expected = {
        "image": (3, 64, 64),
        "points": (512, 3),
        "occupancies": (512,),
        "points_iou": (N_POINTS, 3),
        "occupancies_iou": (N_POINTS,),
        "pointcloud": (3000, 3),
        "normals": (3000, 3),
        "camera_mat": (3, 3),
        "world_mat": (3, 4),
    }
    for key, shape in expected.items():
        assert isinstance(item[key], torch.Tensor) and item[key].dtype == torch.float32, key
        assert tuple(item[key].shape) == shape, key
    assert 0 <= item["image"].min() and item["image"].max() <= 1
    assert set(item["occupancies"].unique().tolist()) <= {0.0, 1.0}
    assert item["category"] == ds.models[0][0] and item["model"] == ds.models[0][1]
    assert ds.categories[item["category_index"]] == item["category"]
    assert 0 <= item["view"] < 3


def test_points_iou_exact_and_subsample_jittered(root):
    ds = ShapeNetDataset(
        root, "test", categories=["chair"], n_points=N_POINTS, with_points_iou=True, random_view=False
    )
    item = ds[0]
    stored = load_sample_dir(root / "03001627" / item["model"])
    np.testing.assert_array_equal(item["points_iou"].numpy(), stored["points"])
    np.testing.assert_array_equal(item["occupancies_iou"].numpy(), stored["occupancies"].astype(np.float32))
    # every subsampled point is a stored point plus ~1e-4 jitter, with that point's label
    _, nearest = cKDTree(stored["points"]).query(item["points"].numpy())
    offset = item["points"].numpy() - stored["points"][nearest]
    assert 0 < np.abs(offset).max() < 1e-3 and 0.5e-4 < offset.std() < 2e-4
    np.testing.assert_array_equal(item["occupancies"].numpy(), stored["occupancies"][nearest])
    assert item["view"] == 0


def test_randomness_is_seeded_per_epoch_and_index(root):
    ds = ShapeNetDataset(root, "train", img_size=32, n_points=256)
    a, b = ds[1], ds[1]
    assert torch.equal(a["points"], b["points"]) and a["view"] == b["view"]
    ds.set_epoch(1)
    c = ds[1]
    assert not torch.equal(a["points"], c["points"])
    other = ShapeNetDataset(root, "train", img_size=32, n_points=256, seed=5)
    assert not torch.equal(a["points"], other[1]["points"])
    views = set()
    for epoch in range(12):
        ds.set_epoch(epoch)
        views.add(ds[0]["view"])
    assert len(views) > 1  # random views in training
    assert {ShapeNetDataset(root, "val", img_size=32)[0]["view"]} == {0}


def test_cached_items_equal_uncached_and_need_no_files_after_the_first_read(root, tmp_path):
    """cache_mb: the same items as without it (two epochs, every field), nothing read again (the files are gone),
    an item changed in place leaves the next one intact, a spent budget reads the files as before, and a pickled
    copy (a spawned DataLoader worker) starts with an empty cache."""
    import pickle

    data = tmp_path / "data"
    shutil.copytree(root, data)
    kw = dict(n_points=64, with_points_iou=True, with_pointcloud=True, with_camera=True)
    plain, cached = ShapeNetDataset(data, "train", **kw), ShapeNetDataset(data, "train", cache_mb=64, **kw)
    tiny = ShapeNetDataset(data, "train", cache_mb=1e-4, **kw)  # too small to keep anything
    epochs = {}
    for epoch in (0, 1):
        for ds in (plain, cached, tiny):
            ds.set_epoch(epoch)
        epochs[epoch] = [plain[i] for i in range(len(plain))]
        for ds in (cached, tiny):
            for i, want in enumerate(epochs[epoch]):
                got = ds[i]
                assert got.keys() == want.keys()
                for k, v in want.items():
                    assert torch.equal(got[k], v) if torch.is_tensor(v) else got[k] == v, (k, i)
    assert pickle.loads(pickle.dumps(cached))._cache == {} and cached._cache
    first = cached[0]
    first["image"].zero_()
    first["pointcloud"].zero_()
    for path in data.rglob("*"):  # every view, points and point cloud of epoch 1 is cached: no file is needed
        if path.suffix in (".npz", ".jpg") and path.name != "cameras.npz":
            path.unlink()
    for i, want in enumerate(epochs[1]):
        got = cached[i]
        assert torch.equal(got["image"], want["image"]) and torch.equal(got["pointcloud"], want["pointcloud"])
    with pytest.raises((AonetError, FileNotFoundError)):
        tiny[0]


def test_categories_by_name_synset_and_errors(root):
    assert ShapeNetDataset(root, "train", categories=["lamp"]).categories == ["03636649"]
    assert ShapeNetDataset(root, "train", categories=["03001627"]).categories == ["03001627"]
    assert resolve_category("Chair") == SYNSETS["chair"] == "03001627"
    with pytest.raises(AonetError, match="unknown category 'sofa-bed'"):
        ShapeNetDataset(root, "train", categories=["sofa-bed"])
    with pytest.raises(FileNotFoundError, match="04256520"):
        ShapeNetDataset(root, "train", categories=["sofa"])
    with pytest.raises(FileNotFoundError, match="nosuch.lst"):
        ShapeNetDataset(root, "nosuch")


def test_metadata_of_the_full_release_with_a_subset_downloaded(root, tmp_path):
    copy = tmp_path / "subset"
    shutil.copytree(root, copy)
    meta = {synset: {"id": synset, "name": name} for name, synset in SYNSETS.items()}
    meta["02691156"]["name"] = "airplane,aeroplane,plane"
    (copy / "metadata.yaml").write_text(yaml.safe_dump(meta))
    ds = ShapeNetDataset(copy, "train")
    assert ds.categories == ["03001627", "03636649"]
    assert ShapeNetDataset(copy, "train", categories="chair,lamp").categories == ds.categories


def test_corrupt_and_missing_files_are_named_or_skipped(root, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    ds = ShapeNetDataset(copy, "train", n_points=64)
    cat, model = ds.models[0]
    bad = copy / cat / model / "points.npz"
    bad.write_bytes(bad.read_bytes()[:1000])  # truncated
    with pytest.raises(AonetError, match=f"{bad}: corrupt"):
        ds[0]
    with pytest.warns(UserWarning, match="skipping"):
        item = ShapeNetDataset(copy, "train", n_points=64, skip_bad=True)[0]
    assert (item["category"], item["model"]) == ds.models[1]

    cat1, model1 = ds.models[1]
    (copy / cat1 / model1 / "pointcloud.npz").unlink()
    with pytest.raises(FileNotFoundError, match="pointcloud.npz: missing"):
        ShapeNetDataset(copy, "train", with_pointcloud=True)[1]
    with pytest.warns(UserWarning, match="skipped 1 of 2 models"):
        skipping = ShapeNetDataset(copy, "train", with_pointcloud=True, skip_bad=True)
    assert len(skipping) == 1 and len(skipping.bad) == 1


def test_load_sample_dir(root):
    sample = load_sample_dir(root / "03636649" / "lamp_0001")
    assert sample["points"].dtype == np.float32 and sample["points"].shape == (N_POINTS, 3)
    assert sample["occupancies"].dtype == bool and 0 < sample["occupancies"].mean() < 0.5
    assert sample["pointcloud"].shape == sample["normals"].shape == (3000, 3)
    np.testing.assert_allclose(np.linalg.norm(sample["normals"], axis=1), 1.0, atol=2e-3)
    assert sample["loc"].shape == (3,) and sample["scale"].shape == ()
    with pytest.raises(FileNotFoundError, match="nope"):
        load_sample_dir(root / "nope")


def test_reads_unpacked_occupancies_and_png_views(tmp_path):
    """Variants found in other ONet-style datasets: bool occupancies, float32 points, RGBA PNG views."""
    model = tmp_path / "02691156" / "m1"
    (model / "img_choy2016").mkdir(parents=True)
    rng = np.random.default_rng(0)
    np.savez(
        model / "points.npz",
        points=rng.uniform(-0.5, 0.5, (100, 3)).astype(np.float32),
        occupancies=rng.random(100) < 0.3,
    )
    Image.new("RGBA", (137, 137), (0, 0, 0, 0)).save(model / "img_choy2016" / "000.png")
    (tmp_path / "02691156" / "test.lst").write_text("m1\n")
    item = ShapeNetDataset(tmp_path, "test", img_size=16, n_points=10)[0]
    assert torch.all(item["image"] == 1.0)  # transparent -> white
    assert item["points"].shape == (10, 3)
