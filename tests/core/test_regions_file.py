"""regions.json: the one writer and the one reader agree; damaged files are one-line refusals."""
import json

import numpy as np
import pytest

from core.errors import AngieInputError
from core.regions_file import RegionsFile, read_header, read_regions


def _write(path, n=3, k=2):
    f = RegionsFile(path, 25.0, n, 64, 48, k)
    for i in range(n):
        f.add(np.full((k, 2), i + 0.123456), np.tile(np.eye(2), (k, 1, 1)) * (i + 1))
    f.close()
    return str(path)


def test_round_trip_header_and_frames(tmp_path):
    p = _write(tmp_path / "regions.json")
    head = read_header(p)
    assert (head["fps"], head["n_frames"], head["width"], head["height"], head["num_regions"]) == (25.0, 3, 64, 48, 2)
    data = read_regions(p)
    assert len(data["frames"]) == 3
    assert data["frames"][2]["mu"][1] == [2.1235, 2.1235]          # rounded to 4 decimals
    assert data["frames"][1]["cov"][0] == [[2.0, 0.0], [0.0, 2.0]]


@pytest.mark.parametrize("text,why", [
    ("", "is not complete JSON"),
    ('{"format": "other"}', "is not an ANGIE regions file"),
    ('{"format": "angie-regions", "version": 1, "fps": 25}', "has a damaged header"),
    ('{"format": "angie-regions", "version": 9, "fps": 25}', "newer version"),
])
def test_damaged_files_are_one_line_refusals(tmp_path, text, why):
    p = tmp_path / "regions.json"
    p.write_text(text)
    for read in (read_header, read_regions):
        with pytest.raises(AngieInputError) as e:
            read(p)
        assert why in str(e.value) and str(p) in str(e.value) and "\n" not in str(e.value)


def test_truncated_file_keeps_a_readable_header(tmp_path):
    """A job killed while writing: the header still says the size; the frames refuse."""
    p = _write(tmp_path / "regions.json")
    text = open(p).read()
    (tmp_path / "cut.json").write_text(text[: len(text) - 20])
    assert read_header(tmp_path / "cut.json")["width"] == 64
    with pytest.raises(AngieInputError, match="is not complete JSON"):
        read_regions(tmp_path / "cut.json")
    assert json.loads(text)["format"] == "angie-regions"
