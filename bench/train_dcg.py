"""DCG training from the embedding cache against DCG's way: CLIP on the JPEG frames every step.

Both epochs train the same model (the paper preset) on the same segments, in the same order
and batch size; the online one decodes each batch's JPEGs and runs the frozen CLIP image
encoder before the same forward/backward. Prints both times and the ratio (target >= 50x on
CPU with --clip tiny, more with ViT-B-32). Weights are seeded random (no download).

    .venv/bin/python bench/train_dcg.py [--clip tiny,ViT-B-32] [--preset paper,demo]
        [--segments 8] [--steps 240] [--threads 1]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.clip.models import ClipModel, load_clip
from pipeline.core.workspace import Workspace
from pipeline.embed.stage import embed
from pipeline.prepare import format as fmt
from tests.factories.dataset import make_dataset
from training.data import Batch, SplitData, batches, epoch_order
from training.dcg.config import preset_config
from training.dcg.train import build_model, load_data, model_spec
from training.inputs import TRAIN, resolve_inputs, text_embeddings
from training.loop import supervised_loss, train_epoch
from training.losses import weighted_sum


def decode_segment(jpegs: list[bytes], clip: ClipModel) -> torch.Tensor:
    """JPEG bytes to CLIP image embeddings [T, d], as DCG does inside its training step."""
    frames = []
    for data in jpegs:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        rgb = torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).permute(2, 0, 1)
        frames.append(clip.preprocess(rgb.float() / 255))
    with torch.no_grad():
        return clip.encode_images(torch.stack(frames)).cpu()


def online_epoch(model, optimizer, data: SplitData, jpegs: list[bytes], clip, order, config):
    """One epoch whose image embeddings come from CLIP on the decoded frames, per batch."""
    model.train()
    for batch in batches(data, config.optim.batch_size, order):
        images = torch.zeros_like(batch.images)
        for row, index in enumerate(batch.indices):
            rows = data.rows_of(index)
            images[row, : rows.stop - rows.start] = decode_segment(jpegs[rows], clip)
        online = Batch(images, batch.signals, batch.targets, batch.valid, batch.indices)
        loss = weighted_sum(supervised_loss(model, online), config.loss_weights)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()


def bench(clip_spec: str, preset: str, segments: int, steps: int, repeats: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        ws = Workspace(Path(tmp) / "ws")
        frames = {"train": segments * steps, "validation": steps}  # train: `steps` per segment
        dataset_id = make_dataset(
            ws, frames_per_split=frames, segments_per_split=segments, shards_per_split=1
        )
        embed(ws, dataset=dataset_id, clip=clip_spec, noise=(), workers=0, device="cpu")
        inputs = resolve_inputs(ws, dataset=dataset_id, concepts="base")
        config = preset_config(preset, epochs=1)
        train = load_data(ws, inputs, TRAIN, config.max_steps)
        table = fmt.read_split(ws.path(fmt.KIND, dataset_id), TRAIN, ["image"])
        jpegs = table.column("image").to_pylist()
        text = text_embeddings(ws, inputs.text_embeddings)
        spec = model_spec(config, text.shape[0], text.shape[1])
        clip = load_clip(clip_spec, device="cpu")
        cached_times, online_times = [], []
        for repeat in range(repeats):
            order = epoch_order(len(train), config.optim.seed, repeat + 1)
            for online in (False, True):
                torch.manual_seed(0)
                model = build_model(spec, text, inputs.logit_scale, train)
                optimizer = torch.optim.Adam(model.parameters(), lr=config.optim.lr)
                started = time.perf_counter()
                if online:
                    online_epoch(model, optimizer, train, jpegs, clip, order, config)
                    online_times.append(time.perf_counter() - started)
                else:
                    train_epoch(
                        model,
                        optimizer,
                        train,
                        order,
                        batch_size=config.optim.batch_size,
                        loss_fn=supervised_loss,
                        weights=config.loss_weights,
                        device=torch.device("cpu"),
                        epoch=1,
                        run_dir=Path(tmp),
                    )
                    cached_times.append(time.perf_counter() - started)
    cached, online = min(cached_times), min(online_times)
    print(
        f"{clip_spec:10s} preset={preset} segments={len(train)} steps={steps} "
        f"batch={config.optim.batch_size} threads={torch.get_num_threads()}: cached epoch "
        f"{cached:.2f}s, CLIP-per-step epoch {online:.2f}s, ratio {online / cached:.1f}x"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip", default="tiny", help="comma-separated --clip specs")
    parser.add_argument("--segments", type=int, default=8)
    parser.add_argument("--steps", type=int, default=240)
    parser.add_argument("--preset", default="paper", help="comma-separated DCG presets")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (both runs)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for spec in args.clip.split(","):
        for preset in args.preset.split(","):
            bench(spec, preset, args.segments, args.steps, args.repeats)


if __name__ == "__main__":
    main()
