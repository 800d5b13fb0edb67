"""Prepared datasets as Hugging Face image datasets: Image feature, ~100-row groups, the card.

Uses the session's prepared dataset (tests/conftest.py).
"""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.core.errors import InputDataError
from pipeline.core.workspace import Workspace
from pipeline.prepare import format as fmt
from pipeline.prepare.shards import write_split
from tests.factories.dataset import make_dataset


def test_load_dataset_yields_pil_images(prepared):
    import datasets
    from PIL import Image

    result, _ = prepared
    loaded = datasets.load_dataset("parquet", data_dir=str(result.path))
    split = next(s for s, n in result.frames.items() if n)
    assert isinstance(loaded[split].features["image"], datasets.Image)
    image = loaded[split][0]["image"]
    assert isinstance(image, Image.Image) and image.size == (224, 224)


def test_row_groups_hold_a_hundred_frames(prepared, tmp_path):
    """Segments of 30 rows streamed into a split: groups of 100, the rest in the last one."""
    result, _ = prepared
    split = next(s for s, n in result.frames.items() if n)
    rows = fmt.read_split(result.path, split, None).slice(0, 1)
    segment = pa.concat_tables([rows] * 30)
    shards = write_split(tmp_path / "data", "train", [segment] * 9)
    meta = pq.ParquetFile(tmp_path / shards[0]["path"]).metadata
    sizes = [meta.row_group(i).num_rows for i in range(meta.num_row_groups)]
    assert sizes == [100, 100, 70] and shards[0]["rows"] == 270
    for shard in fmt.split_shards(result.path, split):
        meta = pq.ParquetFile(shard).metadata
        assert all(
            meta.row_group(i).num_rows <= fmt.ROW_GROUP_ROWS for i in range(meta.num_row_groups)
        )


def test_card_parses_names_no_local_path_and_documents_columns(prepared):
    from huggingface_hub import DatasetCard

    result, _ = prepared
    text = (result.path / fmt.CARD).read_text()
    card = DatasetCard.load(result.path / fmt.CARD)
    features = {f["name"]: f for f in card.data.dataset_info["features"]}
    assert features["image"]["dtype"] == "image"
    assert str(result.path) not in text and str(result.path.parents[2]) not in text
    assert 'load_dataset("parquet", data_dir="path/to/' in text
    assert 'load_dataset("ORG/NAME")' in text
    for column in fmt.FRAME_SCHEMA.names:
        assert f"| `{column}` |" in text
    assert "metres" in text and "m/s" in text and "degrees" in text
    for key in ("schafer2018commute", "echterhoff2024gridlock", "lai2024drive"):
        assert key in text


def test_a_schema_1_dataset_is_refused_with_prepare_again(tmp_path):
    ws = Workspace(tmp_path / "ws")
    dataset_id = make_dataset(ws, frames_per_split=2, shards_per_split=1)
    shard = fmt.split_shards(ws.path(fmt.KIND, dataset_id), "train")[0]
    table = pq.read_table(shard)
    old = table.set_column(
        table.schema.get_field_index("image"), "image", fmt.image_bytes(table.column("image"))
    )
    pq.write_table(old.replace_schema_metadata(None), shard)
    assert old.schema.field("image").type == pa.binary()
    with pytest.raises(InputDataError, match="run pipeline prepare again") as caught:
        fmt.read_split(ws.path(fmt.KIND, dataset_id), "train", ["segment_id"])
    assert "\n" not in str(caught.value)
