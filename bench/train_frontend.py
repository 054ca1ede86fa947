"""Train the keypoint frontend's stacked hourglass on synthetic renders of the MANN training clips.

Two configurations:

- ``--preset cpu`` (default): a small hourglass (1 stack, width 64, depth 4, 256 x 256 input) trained
  for ``--minutes`` on one CPU thread, Adam lr 1e-3, batch 8, renders made on the fly;
- ``--preset full``: the paper's size (2 stacks, width 256, depth 4), RMSprop lr 2.5e-4, batch 16,
  for a GPU (``--device auto`` picks it), e.g.
  ``python bench/train_frontend.py --preset full --steps 40000 --out runs/frontend/full.safetensors``.

Training is resumable: rerunning with the same ``--out`` continues from the checkpoint. At the end the
script writes ``<out>.json`` with the run's settings, steps, time and last losses; evaluate with
``python bench/bench_frontend.py --checkpoint <out>``.

Test clips never reach training: poses come from ``../shared/data/mann-dog/train`` only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from estimators.frontend.hourglass import HourglassConfig  # noqa: E402
from estimators.frontend.synthetic import SyntheticRGBD, mann_poses  # noqa: E402
from estimators.frontend.train import FrontendTrainer, TrainConfig  # noqa: E402
from hgplvm.atomic import atomic_write  # noqa: E402
from tests.conftest import shared_data_dir  # noqa: E402

PRESETS = {
    "cpu": (HourglassConfig(num_stacks=1, depth=4, width=64), dict(optimiser="adam", lr=1e-3, batch_size=8)),
    "full": (HourglassConfig(num_stacks=2, depth=4, width=256), dict(optimiser="rmsprop", lr=2.5e-4, batch_size=16)),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    ap.add_argument("--minutes", type=float, default=8.0, help="wall-clock budget (the run stops at the first of this and --steps)")
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--frame-step", type=int, default=5, help="every n-th frame of each training clip")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "runs" / "frontend" / "cpu.safetensors"))
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    network, opt = PRESETS[args.preset]
    pool = mann_poses(shared_data_dir() / "mann-dog" / "train", step=args.frame_step, progress=not args.no_progress)
    data = SyntheticRGBD(pool)
    config = TrainConfig(steps=args.steps, seed=args.seed, checkpoint_every=50, validate_every=50, **opt)
    validation = data.training_batch(16, seed=[args.seed, 0])
    trainer = FrontendTrainer(data, config, network=network, checkpoint=args.out, device=args.device, validation=validation)
    start_step = trainer.step
    print(
        f"{args.preset}: {pool.num_frames} training poses from {len(set(pool.clip))} clips, "
        f"{trainer.model.num_parameters():,} parameters, device {trainer.device}, resuming at step {start_step}",
        flush=True,
    )
    t0 = time.perf_counter()
    last = None
    from tqdm.auto import tqdm

    with tqdm(disable=args.no_progress, desc="train", unit="step", initial=start_step) as bar:
        for state in trainer.iter_train():
            last = state
            bar.update(1)
            bar.set_postfix(loss=f"{state.loss:.4f}", val=f"{state.validation or float('nan'):.4f}")
            if time.perf_counter() - t0 > 60 * args.minutes:
                break
    trainer.save()
    seconds = time.perf_counter() - t0
    summary = {
        "preset": args.preset,
        "network": asdict(trainer.model.config),
        "parameters": trainer.model.num_parameters(),
        "train_config": asdict(config),
        "training_poses": pool.num_frames,
        "frame_step": args.frame_step,
        "steps": trainer.step,
        "steps_this_run": trainer.step - start_step,
        "images_this_run": (trainer.step - start_step) * config.batch_size,
        "seconds_this_run": seconds,
        "threads": args.threads,
        "device": str(trainer.device),
        "last_loss": None if last is None else last.loss,
        "validation_loss": trainer.validation_loss(),
        "checkpoint": str(args.out),
    }
    out = Path(str(args.out) + ".json")
    with atomic_write(out) as tmp, open(tmp, "w") as fh:
        json.dump(summary, fh, indent=2)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
