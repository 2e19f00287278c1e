"""Train the project's own trunk/post segmenter and export it to models/trunks.onnx.

    .venv/bin/python tools/train_segmenter.py                      # what `make model` runs
    .venv/bin/python tools/train_segmenter.py --epochs 1 --post-epochs 0 --out /tmp/trunks_smoke.onnx  # smoke run

Needs torch (`pip install -e '.[train]'`); torch is used for training only, the appliance runs
the exported ONNX file with onnxruntime.

Data. Frames are rendered with the project's own exporter (`sim/render/dataset.py`, the same
code as `seetree sim dataset`) on maps/demo_orchard.geojson, one folder per training seed under
--data-dir, and reused when a folder already holds the requested number of frames. Labels come
from the 16-bit instance masks and the JSON `instances` list: pixels of a "tree" instance are
class 1 (trunk), of a "post" class 2 (post), everything else class 0 (background). Only the
adjacent rows are labelled: an instance whose depth is NEAR_LABEL_DEPTH_M or more (the next
row, >= 3 m away in both maps, while the adjacent row is within 1.5 m) is background. The width
pipeline drops such trunks anyway (depth filter, 2 m), and teaching the model to leave them out
keeps a far trunk seen beside a near one from merging with it into one component, which would
corrupt the near trunk's width.

Preprocessing is the segmenter's own: `Letterbox.fit/apply` (grey 114) to the model input,
RGB scaled to 0..1, channels first. Targets are the full-resolution one-hot labels
area-averaged onto the letterboxed grid (INTER_AREA), i.e. soft labels: an input pixel that is
half trunk has target 0.5. Trained on them, the logits carry the sub-pixel edge position that
the decoder's bilinear warp back to the frame recovers.

Network: a small U-Net-like encoder-decoder (3x3 conv + BN + ReLU encoder at strides 2..16,
1x1 + depthwise 3x3 decoder back to stride 2), whose head predicts each stride-2 cell's 2x2
sub-pixels (pixel shuffle): logits at the full input resolution for the cost of stride 2.
Loss: soft-target cross-entropy weighted up near mask edges, plus soft Dice on the trunk and
post channels. Random horizontal flips, random crops in width (full height is kept: the near
row reaches the image bottom), colour / brightness / contrast jitter and sensor noise.

Two phases, each with a fresh AdamW and a one-cycle schedule:
1. `--epochs` (8) over the training frames, lr 3e-3, all pixels weighted alike;
2. `--post-epochs` (2), lr 1e-3: posts are ~10x rarer than trunks and phase 1 alone leaves
   them weak, so post pixels get an extra cross-entropy weight (`--post-weight` 3) and frames
   showing a near post are drawn 3x as often (`--post-oversample`).
Everything is seeded (`--seed` for phase 1, seed + 1 for phase 2); `--phase1-checkpoint` saves
the weights between the phases and `--init` starts phase 2 from such a file.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from seetree_appliance.perception.letterbox import Letterbox

FRAME_HW = (480, 848)                      # D435 colour, the frames the appliance sees
INPUT_HW = (240, 432)                      # exactly 1/2 of the frame, 4 px grey each side; a multiple of 16
NAMES = {0: "background", 1: "trunk", 2: "post"}
CLASS_OF = {"tree": 1, "post": 2}
NEAR_LABEL_DEPTH_M = 2.5                   # instances at or beyond this depth are labelled background
DEFAULT_SEEDS = (100, 101, 102, 103, 104)   # the last one is the validation seed
DEFAULT_MAP = REPO / "maps" / "demo_orchard.geojson"


# ----------------------------------------------------------------------------- data

def render_seed(folder: Path, n_images: int, seed: int, map_path: Path) -> None:
    """Render one training seed with `seetree sim dataset` (the project's exporter, mixed
    lighting), unless the folder already holds that many frames."""
    if (folder / "data").is_dir() and len(list((folder / "data").glob("*.json"))) >= n_images:
        return
    from seetree_appliance.cli import main as seetree

    rc = seetree(["sim", "dataset", "--out", str(folder), "--images", str(n_images), "--seed", str(seed),
                  "--map", str(map_path)])
    if rc:
        raise SystemExit(f"rendering seed {seed} failed (exit {rc})")


def label_frame(mask_ids: np.ndarray, record: dict) -> np.ndarray:
    """(H, W) uint8 class ids from an instance-id mask and the frame's JSON."""
    lut = np.zeros(int(mask_ids.max()) + 1, np.uint8)
    for inst in record["instances"]:
        iid = int(inst["instance_id"])
        if iid < lut.size and inst["depth_m"] < NEAR_LABEL_DEPTH_M:
            lut[iid] = CLASS_OF[inst["class"]]
    return lut[mask_ids]


def soft_target(labels: np.ndarray, letterbox: Letterbox) -> np.ndarray:
    """(3, in_h, in_w) uint8 class fractions x 255 on the letterboxed grid; padding is background."""
    new_h, new_w = letterbox.resized_size_px
    in_h, in_w = letterbox.input_size_px
    out = np.zeros((3, in_h, in_w), np.float32)
    out[0] = 1.0
    for c in range(3):
        onehot = (labels == c).astype(np.float32)
        area = cv2.resize(onehot, (new_w, new_h), interpolation=cv2.INTER_AREA)
        out[c, letterbox.pad_top_px:letterbox.pad_top_px + new_h,
            letterbox.pad_left_px:letterbox.pad_left_px + new_w] = area
    return np.round(out * 255).astype(np.uint8)


def load_folder(folder: Path, letterbox: Letterbox) -> tuple[np.ndarray, np.ndarray]:
    """(N, in_h, in_w, 3) uint8 letterboxed RGB and (N, 3, in_h, in_w) uint8 soft targets."""
    names = sorted(p.stem for p in (folder / "data").glob("*.json"))
    images, targets = [], []
    for name in names:
        record = json.loads((folder / "data" / f"{name}.json").read_text())
        bgr = cv2.imread(str(folder / "rgb" / f"{name}.png"), cv2.IMREAD_COLOR)
        ids = cv2.imread(str(folder / "masks" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        images.append(letterbox.apply(rgb))
        targets.append(soft_target(label_frame(ids, record), letterbox))
    return np.stack(images), np.stack(targets)


# ----------------------------------------------------------------------------- model

def build_model(width: int = 12):
    import torch
    from torch import nn

    def conv(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
        return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
                             nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

    def merge(cin: int, cout: int) -> nn.Sequential:
        """Decoder step: 1x1 mix of the upsampled and skip features, then a depthwise 3x3."""
        return nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                             nn.Conv2d(cout, cout, 3, padding=1, groups=cout, bias=False), nn.BatchNorm2d(cout),
                             nn.ReLU(inplace=True))

    class TrunkNet(nn.Module):
        """Encoder at strides 2, 4, 8, 16; decoder back to stride 2 with skips; the head predicts
        the 2x2 sub-pixels of each stride-2 cell (pixel shuffle), so the logits are at the full
        input resolution without any full-resolution convolution."""

        def __init__(self, w: int) -> None:
            super().__init__()
            c1, c2, c3, c4 = w, 2 * w, 3 * w, 4 * w
            self.enc1 = nn.Sequential(conv(3, c1, 2), conv(c1, c1))                  # 1/2
            self.enc2 = nn.Sequential(conv(c1, c2, 2), conv(c2, c2))                 # 1/4
            self.enc3 = nn.Sequential(conv(c2, c3, 2), conv(c3, c3))                 # 1/8
            self.enc4 = nn.Sequential(conv(c3, c4, 2), conv(c4, c4, dilation=2),
                                      conv(c4, c4, dilation=4))                       # 1/16, wide context
            self.dec3 = merge(c4 + c3, c3)
            self.dec2 = merge(c3 + c2, c2)
            self.dec1 = merge(c2 + c1, c1)
            self.head = nn.Conv2d(c1, 4 * len(NAMES), 1)
            self.shuffle = nn.PixelShuffle(2)
            self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)

        def forward(self, x):
            e1 = self.enc1(x)
            e2 = self.enc2(e1)
            e3 = self.enc3(e2)
            e4 = self.enc4(e3)
            d3 = self.dec3(torch.cat([self.up(e4), e3], 1))
            d2 = self.dec2(torch.cat([self.up(d3), e2], 1))
            d1 = self.dec1(torch.cat([self.up(d2), e1], 1))
            return self.shuffle(self.head(d1))

    return TrunkNet(width)


# ----------------------------------------------------------------------------- training

def augment(images, targets, rng: np.random.Generator, crop_w: int):
    """Random width crop (offset a multiple of 16, the network's stride), flip, photometric jitter."""
    import torch

    n, _, _, w = images.shape
    x0 = int(rng.integers(0, (w - crop_w) // 16 + 1)) * 16
    images = images[..., x0:x0 + crop_w]
    targets = targets[..., x0:x0 + crop_w]
    if rng.random() < 0.5:
        images, targets = images.flip(-1), targets.flip(-1)
    gain = torch.from_numpy(rng.uniform(0.7, 1.3, (n, 1, 1, 1)).astype(np.float32))
    tint = torch.from_numpy(rng.uniform(0.9, 1.1, (n, 3, 1, 1)).astype(np.float32))
    offset = torch.from_numpy(rng.uniform(-0.08, 0.08, (n, 1, 1, 1)).astype(np.float32))
    contrast = torch.from_numpy(rng.uniform(0.75, 1.25, (n, 1, 1, 1)).astype(np.float32))
    mean = images.mean(dim=(1, 2, 3), keepdim=True)
    images = (images - mean) * contrast + mean
    images = images * gain * tint + offset
    images = images + torch.randn_like(images) * float(rng.uniform(0.0, 0.03))
    return images.clamp(0.0, 1.0), targets


def loss_fn(logits, target, edge_weight: float = 4.0, dice_weight: float = 0.5, post_weight: float = 3.0):
    import torch.nn.functional as F

    logp = F.log_softmax(logits, 1)
    ce = -(target * logp).sum(1)                                  # (n, h, w)
    fg = target[:, 1:].sum(1, keepdim=True)
    band = (F.max_pool2d(fg, 5, 1, 2) - (-F.max_pool2d(-fg, 5, 1, 2))).squeeze(1)  # dilate - erode
    weight = 1.0 + edge_weight * band + post_weight * target[:, 2]   # posts are rare: weigh them up
    ce = (ce * weight).sum() / weight.sum()
    p = logp.exp()[:, 1:]
    t = target[:, 1:]
    inter = (p * t).sum(dim=(0, 2, 3))
    dice = 1.0 - (2 * inter + 1.0) / (p.sum(dim=(0, 2, 3)) + t.sum(dim=(0, 2, 3)) + 1.0)
    return ce + dice_weight * dice.mean()


def export_onnx(model, path: Path, info: dict) -> None:
    import onnx
    import torch

    model.eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    dummy = torch.full((1, 3) + INPUT_HW, 114 / 255)
    torch.onnx.export(model, dummy, str(tmp), input_names=["images"], output_names=["logits"],
                      opset_version=17, do_constant_folding=True, dynamo=False)
    proto = onnx.load(str(tmp))
    meta = {"names": repr(NAMES), "imgsz": repr(list(INPUT_HW)), "description": "seetree trunk/post semantic "
            "segmenter (tools/train_segmenter.py)", **{k: str(v) for k, v in info.items()}}
    del proto.metadata_props[:]
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(proto)
    onnx.save(proto, str(tmp))
    tmp.replace(path)


def evaluate(model, images, targets, batch: int = 8) -> dict:
    """Pixel IoU of trunk and post (arg-max) on held-out frames, at the input resolution."""
    import torch

    model.eval()
    inter = np.zeros(3)
    union = np.zeros(3)
    with torch.no_grad():
        for i in range(0, len(images), batch):
            x = torch.from_numpy(images[i:i + batch]).permute(0, 3, 1, 2).float() / 255.0
            pred = model(x).argmax(1).numpy()
            true = targets[i:i + batch].argmax(1)
            for c in (1, 2):
                inter[c] += np.logical_and(pred == c, true == c).sum()
                union[c] += np.logical_or(pred == c, true == c).sum()
    model.train()
    return {"iou_trunk": inter[1] / max(union[1], 1), "iou_post": inter[2] / max(union[2], 1)}


def train_phase(model, images, targets, val, rng, *, epochs: int, lr: float, batch: int, crop_width: int,
                post_oversample: float, post_weight: float, name: str) -> float:
    """One training phase (fresh AdamW, one-cycle schedule); returns the last smoothed loss."""
    import torch
    from tqdm import tqdm

    n = len(images)
    has_post = (targets[:, 2].amax(dim=(1, 2)) > 127).numpy()
    draw_p = np.where(has_post, post_oversample, 1.0)
    draw_p = draw_p / draw_p.sum()
    steps_per_epoch = n // batch
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=epochs * steps_per_epoch, pct_start=0.15)
    print(f"{name}: {epochs} epochs x {steps_per_epoch} steps, lr {lr}, crop {crop_width}, posts drawn "
          f"{post_oversample}x ({int(has_post.sum())} of {n} frames show a near post), post weight {post_weight}",
          flush=True)
    model.train()
    running = 0.0
    for epoch in range(epochs):
        if post_oversample == 1.0:
            order = rng.permutation(n)
        else:                                                      # an epoch = n draws, posts oversampled
            order = rng.choice(n, size=n, replace=True, p=draw_p)
        bar = tqdm(range(steps_per_epoch), desc=f"{name} epoch {epoch + 1}/{epochs}", unit="batch")
        for step in bar:
            idx = torch.from_numpy(order[step * batch:(step + 1) * batch])
            x = images[idx].permute(0, 3, 1, 2).float() / 255.0
            t = targets[idx].float() / 255.0
            x, t = augment(x, t, rng, crop_width)
            loss = loss_fn(model(x), t, post_weight=post_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            running = 0.9 * running + 0.1 * loss.item() if step else loss.item()
            bar.set_postfix(loss=f"{running:.4f}")
        if (epoch + 1) % 4 == 0 or epoch + 1 == epochs:
            m = evaluate(model, *val)
            print(f"{name} epoch {epoch + 1}: loss {running:.4f}, validation IoU trunk {m['iou_trunk']:.4f} "
                  f"post {m['iou_post']:.4f}", flush=True)
    return running


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(REPO / "models" / "trunks.onnx"))
    ap.add_argument("--data-dir", default="/tmp/seg_train", help="rendered training frames, one folder per seed")
    ap.add_argument("--map", default=str(DEFAULT_MAP))
    ap.add_argument("--seeds", default=",".join(map(str, DEFAULT_SEEDS)),
                    help="rendering seeds; the last one is held out for validation")
    ap.add_argument("--images-per-seed", type=int, default=300)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--crop-width", type=int, default=224)
    ap.add_argument("--width", type=int, default=12, help="channels of the first encoder stage")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="seed of the weights, batches and augmentation "
                    "(phase 2 uses seed + 1)")
    ap.add_argument("--epochs", type=int, default=8, help="phase 1: all classes, uniform frames")
    ap.add_argument("--lr", type=float, default=3e-3, help="phase 1 peak learning rate")
    ap.add_argument("--post-epochs", type=int, default=0, help="phase 2: posts weighted up (default 0: none)")
    ap.add_argument("--post-lr", type=float, default=1e-3, help="phase 2 peak learning rate")
    ap.add_argument("--post-oversample", type=float, default=3.0,
                    help="phase 2: frames showing a near post are drawn this many times as often")
    ap.add_argument("--post-weight", type=float, default=3.0, help="phase 2: extra cross-entropy weight of post pixels")
    ap.add_argument("--phase1-checkpoint", help="save the torch state_dict after phase 1 here")
    ap.add_argument("--init", help="start phase 2 from this phase-1 state_dict (from --phase1-checkpoint) "
                    "instead of training phase 1")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    t_start = time.perf_counter()

    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    data_dir = Path(args.data_dir)
    letterbox = Letterbox.fit(FRAME_HW, INPUT_HW)
    parts = []
    for s in seeds:
        folder = data_dir / f"seed_{s}"
        render_seed(folder, args.images_per_seed, s, Path(args.map))
        parts.append(load_folder(folder, letterbox))
        print(f"seed {s}: {len(parts[-1][0])} frames from {folder}", flush=True)
    val = parts[-1] if len(parts) > 1 else (parts[0][0][:32], parts[0][1][:32])
    train_parts = parts[:-1] if len(parts) > 1 else parts
    images = torch.from_numpy(np.concatenate([p[0] for p in train_parts]))          # N, H, W, 3 uint8
    targets = torch.from_numpy(np.concatenate([p[1] for p in train_parts]))         # N, 3, H, W uint8
    n = len(images)
    print(f"{n} training frames, {len(val[0])} validation frames, input {INPUT_HW}", flush=True)

    model = build_model(args.width)
    params = sum(p.numel() for p in model.parameters())
    print(f"model: {params} parameters", flush=True)
    common = {"batch": args.batch, "crop_width": args.crop_width}
    if args.init:
        model.load_state_dict(torch.load(args.init))
        print(f"phase 1 skipped: weights from {args.init}", flush=True)
    else:
        train_phase(model, images, targets, val, rng, epochs=args.epochs, lr=args.lr, post_oversample=1.0,
                    post_weight=0.0, name="phase 1", **common)
        if args.phase1_checkpoint:
            torch.save(model.state_dict(), args.phase1_checkpoint)
    t_phase2 = time.perf_counter()
    if args.post_epochs:
        torch.manual_seed(args.seed + 1)
        train_phase(model, images, targets, val, np.random.default_rng(args.seed + 1), epochs=args.post_epochs,
                    lr=args.post_lr, post_oversample=args.post_oversample, post_weight=args.post_weight,
                    name="phase 2", **common)
    train_s = time.perf_counter() - t_start
    final = evaluate(model, *val)
    info = {"training_seeds": seeds[:-1] if len(seeds) > 1 else seeds, "validation_seed": seeds[-1],
            "training_frames": n, "epochs": args.epochs, "post_epochs": args.post_epochs,
            "crop_width": args.crop_width, "post_oversample": args.post_oversample, "post_weight": args.post_weight,
            "train_seed": args.seed, "parameters": params, "near_label_depth_m": NEAR_LABEL_DEPTH_M,
            "val_iou_trunk": round(final["iou_trunk"], 4), "val_iou_post": round(final["iou_post"], 4),
            "seconds_this_run": round(train_s), "seconds_phase2": round(time.perf_counter() - t_phase2)}
    export_onnx(model, Path(args.out), info)
    size_mb = Path(args.out).stat().st_size / 1e6
    print(f"wrote {args.out} ({size_mb:.2f} MB) after {train_s / 60:.1f} min: {json.dumps(info)}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
