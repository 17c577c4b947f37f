import json

import numpy as np
import pytest

from safepred.data.tubs import TubLabelConfig, decode_tubs
from safepred.errors import DataError
from safepred.systems.donkey.tub import TubReader, TubWriter, image_file_name

INPUTS = ["cam/image_array", "user/angle", "user/throttle", "user/mode", "pos/cte"]
TYPES = ["image_array", "float", "float", "str", "float"]


def _write(path, n=7, max_len=3, deleted=()):
    rng = np.random.default_rng(0)
    with TubWriter(path, INPUTS, TYPES, {"who": "test"}, max_catalog_len=max_len) as tub:
        for i in range(n):
            tub.write({"cam/image_array": rng.integers(0, 255, (120, 160, 3), dtype=np.uint8),
                       "user/angle": 0.1 * i, "user/throttle": 0.5, "user/mode": "user",
                       "pos/cte": 0.1 * i, "ignored/key": 1})
        tub.delete(list(deleted))
    return path


def test_layout_matches_donkeycar(tmp_path):
    tub = _write(tmp_path / "tub", n=7, max_len=3, deleted=[1])
    lines = (tub / "manifest.json").read_text().splitlines()
    assert len(lines) == 5
    assert json.loads(lines[0]) == INPUTS and json.loads(lines[1]) == TYPES
    cat = json.loads(lines[4])
    assert cat["paths"] == ["catalog_0.catalog", "catalog_1.catalog", "catalog_2.catalog"]
    assert cat["current_index"] == 7 and cat["max_len"] == 3 and cat["deleted_indexes"] == [1]
    assert "sessions" in json.loads(lines[3])
    first = (tub / "catalog_0.catalog").read_text().splitlines()[0]
    record = json.loads(first)
    assert first == json.dumps(record, sort_keys=True)
    assert record["cam/image_array"] == "0_cam_image_array_.jpg" == image_file_name(0, INPUTS[0])
    assert {"_index", "_timestamp_ms", "_session_id"} <= set(record) and "ignored/key" not in record
    cman = json.loads((tub / "catalog_1.catalog_manifest").read_text())
    assert cman["start_index"] == 3 and len(cman["line_lengths"]) == 3
    assert (tub / "images" / "6_cam_image_array_.jpg").is_file()


def test_roundtrip_skips_deleted(tmp_path):
    reader = TubReader(_write(tmp_path / "tub", n=7, deleted=[1, 5]))
    records = list(reader)
    assert len(reader) == 5 and [r["_index"] for r in records] == [0, 2, 3, 4, 6]
    assert reader.load_image(records[0]).shape == (120, 160, 3)


def test_interrupted_tub_is_not_left_in_place(tmp_path):
    with pytest.raises(RuntimeError), TubWriter(tmp_path / "tub", INPUTS, TYPES) as tub:
        tub.write({"user/angle": 0.0})
        raise RuntimeError("crash")
    assert not (tmp_path / "tub").exists() and not list(tmp_path.iterdir())


def test_donkeycar_reads_our_tub_and_we_read_donkeycars(tmp_path):
    tub_v2 = pytest.importorskip("donkeycar.parts.tub_v2")
    ours = _write(tmp_path / "ours", n=5, max_len=2, deleted=[3])
    reader_dk = tub_v2.Tub(str(ours), read_only=True)
    theirs = list(reader_dk)
    reader_dk.close()
    assert [r["_index"] for r in theirs] == [0, 1, 2, 4]
    assert theirs[2]["cam/image_array"] == "2_cam_image_array_.jpg"

    dk = tub_v2.Tub(str(tmp_path / "theirs"), inputs=INPUTS, types=TYPES, max_catalog_len=2)
    for i in range(5):
        dk.write_record({"cam/image_array": np.full((120, 160, 3), 30 * i, np.uint8),
                         "user/angle": 0.2 * i, "user/throttle": 0.3, "user/mode": "user",
                         "pos/cte": -0.1 * i})
    dk.delete_records([2])
    dk.close()
    reader = TubReader(tmp_path / "theirs")
    records = list(reader)
    assert [r["_index"] for r in records] == [0, 1, 3, 4]
    assert np.isclose(records[3]["pos/cte"], -0.4)
    img = reader.load_image(records[1])
    assert img.shape == (120, 160, 3) and abs(float(img.mean()) - 30) < 3


def test_bad_tubs_get_clear_errors(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        TubReader(tmp_path / "missing")
    tub = _write(tmp_path / "tub", n=4)
    with open(tub / "catalog_0.catalog", "a") as fh:
        fh.write("{not json\n")
    with pytest.raises(DataError, match=r"catalog_0.catalog line 4"):
        list(TubReader(tub))
    tub2 = _write(tmp_path / "tub2", n=2)
    (tub2 / "images" / "1_cam_image_array_.jpg").unlink()
    reader = TubReader(tub2)
    with pytest.raises(DataError, match="1_cam_image_array_.jpg.*missing"):
        [reader.load_image(r) for r in reader]


def test_decode_with_key_threshold_csv_and_cache(tmp_path):
    tub = _write(tmp_path / "tub", n=6, max_len=4)
    label = TubLabelConfig(key="pos/cte", threshold=0.25)
    store = decode_tubs([str(tub)], tmp_path / "out", 32, label, progress=False)
    ep = store.load(0)
    assert ep.images.shape == (6, 32, 32, 3)
    assert ep.safe.tolist() == [1, 1, 1, 0, 0, 0]
    assert np.allclose(ep.actions[:, 0], 0.1 * np.arange(6))
    again = decode_tubs([str(tub)], tmp_path / "out", 32, label, progress=False)
    assert again.root == store.root  # same content: decoded once

    csv = tmp_path / "labels.csv"
    csv.write_text("Filename,Label\n" + "".join(f"{i}_cam_image_array_.jpg,{i % 2}\n"
                                                for i in range(6)))
    store = decode_tubs([str(tub)], tmp_path / "out", 32, TubLabelConfig(csv=str(csv)),
                        progress=False)
    assert store.load(0).safe.tolist() == [0, 1, 0, 1, 0, 1]

    csv.write_text("Filename,Label\n99_cam_image_array_.jpg,1\n")
    with pytest.raises(DataError, match="names 1 image.*found in no tub"):
        decode_tubs([str(tub)], tmp_path / "out", 32, TubLabelConfig(csv=str(csv)),
                    progress=False)
    with pytest.raises(DataError, match="no key 'safety/safe'"):
        decode_tubs([str(tub)], tmp_path / "out", 32,
                    TubLabelConfig(key="safety/safe", threshold=None), progress=False)


@pytest.mark.parametrize("escape", ["../outside.jpg", "ABSOLUTE"])
def test_tub_files_are_confined_to_their_folder(tmp_path, escape):
    tub = _write(tmp_path / "tub", n=3, max_len=10)
    outside = tmp_path / "outside.jpg"
    (tub / "images" / "0_cam_image_array_.jpg").rename(outside)  # a real image, elsewhere
    name = str(outside) if escape == "ABSOLUTE" else escape
    cat = tub / "catalog_0.catalog"
    lines = cat.read_text().splitlines()
    rec = json.loads(lines[0])
    rec["cam/image_array"] = name
    lines[0] = json.dumps(rec, sort_keys=True)
    cat.write_text("\n".join(lines) + "\n")
    reader = TubReader(tub)
    with pytest.raises(DataError, match="outside"):
        reader.load_image(next(iter(reader)))
    # catalogs too
    manifest = (tub / "manifest.json").read_text().splitlines()
    c = json.loads(manifest[4])
    c["paths"] = [str(tmp_path / "x.catalog") if escape == "ABSOLUTE" else "../x.catalog"]
    manifest[4] = json.dumps(c)
    (tub / "manifest.json").write_text("\n".join(manifest) + "\n")
    with pytest.raises(DataError, match="outside the tub folder"):
        TubReader(tub)


def test_label_csv_rows_name_their_tub_when_image_names_repeat(tmp_path):
    a, b = _write(tmp_path / "tub_a", n=4), _write(tmp_path / "tub_b", n=4)
    names = [f"{i}_cam_image_array_.jpg" for i in range(4)]
    csv = tmp_path / "labels.csv"
    csv.write_text("Filename,Label\n" + "".join(f"{n},1\n" for n in names))
    with pytest.raises(DataError, match="several tubs"):  # donkeycar repeats names per tub
        decode_tubs([str(a), str(b)], tmp_path / "o1", 32, TubLabelConfig(csv=str(csv)),
                    progress=False)
    csv.write_text("Filename,Label\n" + "".join(f"tub_a/images/{n},1\n" for n in names)
                   + "".join(f"tub_b/{n},{i % 2}\n" for i, n in enumerate(names)))
    store = decode_tubs([str(a), str(b)], tmp_path / "o2", 32, TubLabelConfig(csv=str(csv)),
                        progress=False)
    assert store.load(0).safe.tolist() == [1, 1, 1, 1]
    assert store.load(1).safe.tolist() == [0, 1, 0, 1]
    csv.write_text("Filename,Label\ntub_a/0_cam_image_array_.jpg,1\n"
                   "tub_a/images/0_cam_image_array_.jpg,0\n")
    with pytest.raises(DataError, match="lines 2 and 3 both label"):
        decode_tubs([str(a)], tmp_path / "o3", 32, TubLabelConfig(csv=str(csv)),
                    progress=False)


def test_a_tub_whose_images_folder_links_elsewhere_is_refused(tmp_path):
    """images/ as a link (to /etc, or to a folder of jpgs outside the tub) is refused before
    anything is read or hashed."""
    import shutil

    tub = _write(tmp_path / "tub", n=3, max_len=10)
    shutil.move(tub / "images", tmp_path / "elsewhere")
    for target in (tmp_path / "elsewhere", "/etc"):
        link = tub / "images"
        if link.is_symlink():
            link.unlink()
        link.symlink_to(target)
        with pytest.raises(DataError, match="is a link to .*outside the tub"):
            TubReader(tub)
