import os

import pytest

from endoufm.datasets.splits import (
    SPLITS_ROOT,
    DatasetError,
    read_split_file,
    resolve_split_folder,
    split_file_path,
    write_split_file,
)


def _write(tmp_path, name, data: bytes):
    path = tmp_path / name
    path.write_bytes(data)
    return str(path)


def test_tabs_spaces_crlf_blank_lines_and_sides(tmp_path):
    path = _write(tmp_path, "s.txt",
                  b"dataset1/keyframe1\t2\tl\r\n\r\ndataset1/keyframe1      3       l\n"
                  b"  dataset2/keyframe3 4 r  \n\n\t\ndataset2/keyframe3\t5\n dataset2/keyframe3 6 3")
    lines = read_split_file(path)
    assert [(ln.folder, ln.frame, ln.side) for ln in lines] == [
        ("dataset1/keyframe1", 2, "l"), ("dataset1/keyframe1", 3, "l"), ("dataset2/keyframe3", 4, "r"),
        ("dataset2/keyframe3", 5, "l"), ("dataset2/keyframe3", 6, "r")]
    assert [ln.line_no for ln in lines] == [1, 3, 4, 7, 8]
    assert lines[2].where() == f"{path}:4"


@pytest.mark.parametrize("text,needle", [
    (b"dataset1/keyframe1\t2\tl\ndataset1/keyframe1\n", ":2: expected 'folder frame [side]'"),
    (b"dataset1/keyframe1 2 l\ndataset1/keyframe1 two l\n", ":2: frame number must be an integer, got 'two'"),
    (b"a 1 l\nb 2 l\nc 3 x\n", ":3: side must be one of l, r"),
    (b"a 1 l extra\n", ":1: expected 'folder frame [side]'"),
    (b"a -3 l\n", ":1: frame number must be >= 0"),
    (b"../a 3 l\n", ":1: folder must be relative"),
])
def test_malformed_lines_name_file_and_line(tmp_path, text, needle):
    path = _write(tmp_path, "bad.txt", text)
    with pytest.raises(DatasetError) as exc:
        read_split_file(path)
    assert needle in str(exc.value) and path in str(exc.value)


def test_empty_and_missing_files(tmp_path):
    with pytest.raises(DatasetError, match="holds no lines"):
        read_split_file(_write(tmp_path, "empty.txt", b"\r\n\n  \n"))
    with pytest.raises(DatasetError, match="split file not found"):
        read_split_file(str(tmp_path / "nope.txt"))


def test_shipped_endovis_splits_parse_with_their_counts():
    folder = os.path.join(SPLITS_ROOT, "endovis")
    counts = {name: len(read_split_file(os.path.join(folder, name))) for name in
              ("train_files.txt", "val_files.txt", "test_files.txt", "test_files_sequence1.txt",
               "test_files_sequence2.txt")}
    assert counts == {"train_files.txt": 15351, "val_files.txt": 1705, "test_files.txt": 551,
                      "test_files_sequence1.txt": 410, "test_files_sequence2.txt": 833}


def test_split_values_resolve(tmp_path):
    folder = tmp_path / "mysplit"
    folder.mkdir()
    for name in ("train_files.txt", "val_files.txt", "test_files.txt"):
        (folder / name).write_text("dataset1/keyframe1 2 l\n")
    assert split_file_path(str(folder), "train") == str(folder / "train_files.txt")
    assert split_file_path(str(folder), "test") == str(folder / "test_files.txt")
    assert split_file_path(str(folder / "val_files.txt"), "test") == str(folder / "val_files.txt")
    assert split_file_path("endovis", "val") == os.path.join(SPLITS_ROOT, "endovis", "val_files.txt")
    seq2 = split_file_path("sequence2", "test")
    assert seq2 == os.path.join(SPLITS_ROOT, "endovis", "test_files_sequence2.txt")
    assert split_file_path("endovis/test_files_sequence1.txt", "test").endswith("test_files_sequence1.txt")
    assert split_file_path("all", "test") is None
    assert resolve_split_folder("endovis") == os.path.join(SPLITS_ROOT, "endovis")
    with pytest.raises(DatasetError, match="neither a folder nor a name under"):
        split_file_path("no_such_split", "train")
    with pytest.raises(DatasetError, match="holds no train_files.txt"):
        split_file_path(str(tmp_path), "train")
    with pytest.raises(DatasetError, match="split must be one of"):
        split_file_path("endovis", "training")


def test_write_split_file_round_trip(tmp_path):
    path = str(tmp_path / "out" / "train_files.txt")
    write_split_file(path, [("rectified01", 5, "l"), ("rectified02", 7, "r")])
    assert open(path, "rb").read() == b"rectified01\t5\tl\nrectified02\t7\tr\n"
    assert [(ln.folder, ln.frame) for ln in read_split_file(path)] == [("rectified01", 5), ("rectified02", 7)]
