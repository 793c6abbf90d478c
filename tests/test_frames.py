"""Frame folders: round trip and a named error for every kind of malformed input."""

import cv2
import numpy as np
import pytest

from space.errors import FrameFolderError
from space.frames import FrameFolderWriter, read_frame_folder


def _write(tmp_path, n=3, dtype=np.uint8, **extra):
    with FrameFolderWriter(tmp_path) as w:
        for i, t in enumerate([0.002, 0.009, 0.010][:n]):
            img = np.full((16, 20), 10 + i, dtype=dtype)
            w.add(
                img, camera="cam0", bracket=0, timestamp_ns=1000 + i, exposure_s=t,
                current_ma=5.0, distance_m=2.5, **extra,
            )  # fmt: skip
    return tmp_path


def _rewrite_csv(folder, transform):
    p = folder / "frames.csv"
    p.write_text(transform(p.read_text()))


def test_round_trip(tmp_path):
    folder = read_frame_folder(_write(tmp_path))
    assert len(folder) == 3 and folder.cameras == ("cam0",)
    ((key, records),) = folder.brackets().items()
    assert key == ("cam0", 0)
    assert [r.exposure_s for r in records] == [0.002, 0.009, 0.010]
    assert records[0].distance_m == 2.5 and records[0].current_ma == 5.0
    img = folder.load(records[1])
    assert img.dtype == np.uint8 and img.shape == (16, 20) and int(img[0, 0]) == 11
    folder.check_reference(0.002)


def test_sixteen_bit_and_colour(tmp_path):
    folder = read_frame_folder(_write(tmp_path, dtype=np.uint16))
    assert folder.load(folder.records[1]).dtype == np.uint16
    colour = np.zeros((16, 20, 3), np.uint8)
    colour[..., 1] = 200
    cv2.imwrite(str(tmp_path / folder.records[0].file), colour)
    grey = read_frame_folder(tmp_path).load(folder.records[0])
    assert grey.ndim == 2 and int(grey[0, 0]) == round(0.587 * 200)
    with pytest.raises(FrameFolderError, match=r"is 20x16 8-bit, other images .* 16-bit"):
        folder.load(folder.records[0])


def test_missing_column(tmp_path):
    _write(tmp_path)
    _rewrite_csv(tmp_path, lambda s: s.replace("current_ma", "current"))
    with pytest.raises(FrameFolderError, match=r"frames.csv: missing column\(s\) current_ma"):
        read_frame_folder(tmp_path)


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (",0.009,", ",-0.009,", r"line 3, column exposure_s: '-0.009' is not positive"),
        (",0.009,", ",0,", r"line 3, column exposure_s: '0' is not positive"),
        (",0.009,", ",fast,", r"line 3, column exposure_s: 'fast' is not a number"),
        (",0.009,", ",nan,", r"line 3, column exposure_s: 'nan' is not finite"),
        (",1001,", ",soon,", r"line 3, column timestamp_ns: 'soon' is not a number"),
    ],
)
def test_bad_values_name_line_and_column(tmp_path, old, new, message):
    _write(tmp_path)
    _rewrite_csv(tmp_path, lambda s: s.replace(old, new, 1))
    with pytest.raises(FrameFolderError, match=message):
        read_frame_folder(tmp_path)


def test_missing_image(tmp_path):
    folder = read_frame_folder(_write(tmp_path))
    (tmp_path / folder.records[2].file).unlink()
    with pytest.raises(FrameFolderError, match=r"line 4, column file: image .* does not exist"):
        read_frame_folder(tmp_path)


def test_unreadable_image(tmp_path):
    folder = read_frame_folder(_write(tmp_path))
    (tmp_path / folder.records[0].file).write_bytes(b"not a png")
    with pytest.raises(FrameFolderError, match="image cannot be read"):
        folder.load(folder.records[0])


def test_mismatched_image_size(tmp_path):
    folder = read_frame_folder(_write(tmp_path))
    cv2.imwrite(str(tmp_path / folder.records[1].file), np.zeros((8, 8), np.uint8))
    folder.load(folder.records[0])
    with pytest.raises(FrameFolderError, match=r"line 3: image .* is 8x8 8-bit, other images"):
        folder.load(folder.records[1])


def test_bracket_without_reference(tmp_path):
    folder = read_frame_folder(_write(tmp_path))
    with pytest.raises(FrameFolderError, match="bracket 0 of camera 'cam0' has no frame at the"):
        folder.check_reference(0.003)


def test_short_row_and_empty_and_missing(tmp_path):
    with pytest.raises(FrameFolderError, match=r"frames\.csv: missing"):
        read_frame_folder(tmp_path)
    _write(tmp_path)
    _rewrite_csv(tmp_path, lambda s: s + "x.png,cam0\n")
    with pytest.raises(FrameFolderError, match="line 5: has"):
        read_frame_folder(tmp_path)
    _rewrite_csv(tmp_path, lambda s: s.splitlines()[0] + "\n")
    with pytest.raises(FrameFolderError, match="no frames"):
        read_frame_folder(tmp_path)


def test_writer_refuses_bad_frames(tmp_path):
    with FrameFolderWriter(tmp_path) as w, pytest.raises(FrameFolderError, match="2D uint8"):
        w.add(np.zeros((4, 4), np.float32), camera="c", bracket=0, timestamp_ns=0,
              exposure_s=0.001, current_ma=1)  # fmt: skip
