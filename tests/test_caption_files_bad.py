"""Caption files and --views that used to be misread: BOM, float frame_index, extra fields."""

from __future__ import annotations

import math
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.clip.captions import load_caption_file
from pipeline.clip.train_config import parse_views, view_problems
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import Workspace
from pipeline.prepare import format as fmt
from tests.factories.dataset import make_dataset

HEADER = "segment_id,frame_index,caption\n"
runner = CliRunner()


def _parquet(path: Path, frame_index: pa.Array) -> Path:
    n = len(frame_index)
    table = pa.table(
        {"segment_id": ["d|r/0"] * n, "frame_index": frame_index, "caption": ["a photo"] * n}
    )
    pq.write_table(table, path)
    return path


def test_a_csv_with_a_bom_reads_like_one_without(tmp_path: Path):
    plain, bom = tmp_path / "plain.csv", tmp_path / "bom.csv"
    plain.write_text(HEADER + "d|r/0,3,a photo of a road\n", encoding="utf-8")
    bom.write_text(HEADER + "d|r/0,3,a photo of a road\n", encoding="utf-8-sig")
    assert bom.read_bytes().startswith(b"\xef\xbb\xbf")
    assert (
        load_caption_file(bom) == load_caption_file(plain) == {("d|r/0", 3): ["a photo of a road"]}
    )


@pytest.mark.parametrize(
    ("frame_index", "shown"),
    [
        (pa.array([0.7], pa.float64()), "0.7"),  # used to be truncated to frame 0
        (pa.array([2.0], pa.float32()), "2.0"),
        (pa.array([True], pa.bool_()), "True"),
        (pa.array(["1.5"], pa.string()), "'1.5'"),
    ],
)
def test_a_parquet_frame_index_that_is_not_an_integer_is_rejected(
    tmp_path: Path, frame_index: pa.Array, shown: str
):
    path = _parquet(tmp_path / "c.parquet", frame_index)
    with pytest.raises(InputDataError, match=rf"row 1 has frame_index {shown}, not an integer"):
        load_caption_file(path)


def test_parquet_and_csv_agree_on_float_frame_indexes(tmp_path: Path):
    csv_path = tmp_path / "c.csv"
    csv_path.write_text(HEADER + "d|r/0,0.0,a photo\n")
    parquet = _parquet(tmp_path / "c.parquet", pa.array([0.0]))
    for path in (csv_path, parquet):
        with pytest.raises(InputDataError, match=r"row 1 has frame_index '?0\.0'?, not an integer"):
            load_caption_file(path)
    integers = _parquet(tmp_path / "int.parquet", pa.array([0, 7], pa.int32()))
    assert set(load_caption_file(integers)) == {("d|r/0", 0), ("d|r/0", 7)}


@pytest.mark.parametrize("value", ["1e3", "0x10", "1_000", "", " "])
def test_a_csv_frame_index_must_be_digits(tmp_path: Path, value: str):
    path = tmp_path / "c.csv"
    path.write_text(HEADER + f"d|r/0,{value},a photo\n")
    with pytest.raises(InputDataError, match=r"row 1 has frame_index .*, not an integer"):
        load_caption_file(path)


def test_a_csv_row_with_more_fields_than_the_header_is_rejected(tmp_path: Path):
    path = tmp_path / "c.csv"
    path.write_text(HEADER + 'd|r/0,0,"a photo, quoted"\nd|r/0,1,a photo, of a road\n')
    with pytest.raises(InputDataError, match="row 2 has 4 fields, more than the header's 3") as e:
        load_caption_file(path)
    assert "quote a caption that contains a comma" in str(e.value)
    path.write_text(HEADER + 'd|r/0,0,"a photo, quoted"\n')
    assert load_caption_file(path) == {("d|r/0", 0): ["a photo, quoted"]}


def test_clip_train_reports_a_bad_caption_row_in_one_line(tmp_path: Path):
    ws = Workspace(tmp_path / "ws")
    dataset_id = make_dataset(ws, frames_per_split=4, segments_per_split=1)
    keys = fmt.read_split(ws.path(fmt.KIND, dataset_id), "train", ["segment_id"])
    captions = tmp_path / "captions.csv"
    captions.write_text(HEADER + f"{keys.column('segment_id')[0]},0,a photo, of a road\n")
    args = ["--workspace", str(ws.root), "clip", "train", "--dataset", dataset_id]
    result = runner.invoke(app, [*args, "--captions", str(captions), "--device", "cpu"])
    assert result.exit_code == InputDataError.exit_code, result.output
    assert "row 1 has 4 fields" in result.output and "Traceback" not in result.output


@pytest.mark.parametrize(
    ("views", "message"),
    [
        (("curve", "curve"), "--views names curve more than once"),
        (("curve", "weather@0.5", "weather"), "--views names weather more than once"),
        (("curve@0.5", "road_works@"), "--views road_works@: the SHARE after @ must be a number"),
        (("curve", "road_works@x"), "--views road_works@x: the SHARE after @ must be a number"),
        (("curve", "road_works@nan"), "--views road_works@nan: the SHARE after @ must be"),
        (("curve", "road_works@inf"), "--views road_works@inf: the SHARE after @ must be"),
    ],
)
def test_bad_views_are_usage_errors(tmp_path: Path, views: tuple[str, ...], message: str):
    assert any(message in problem for problem in view_problems(views))
    args = ["--workspace", str(tmp_path / "ws"), "clip", "train", "--views", ",".join(views)]
    result = runner.invoke(app, args)
    assert result.exit_code == UsageError.exit_code, result.output
    assert message in " ".join(result.output.split())


def test_an_empty_share_is_not_read_as_zero():
    assert math.isnan(parse_views(("road_works@",))[0][1])
    assert parse_views(("curve", "weather@0.5")) == [("curve", 0.0), ("weather", 0.5)]
    assert view_problems(("curve", "weather@0.5", "all@0.75")) == []
