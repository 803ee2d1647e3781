#!/usr/bin/env python3
"""Train the small building / not-building segmenter shipped with the package, on the site zoo's tuning split.

    python3 scripts/train_zoo_segmenter.py --work /tmp/zoo_seg --iterations 1500 \
        --out bim_align/priors/models/zoo_building.onnx

It generates the zoo surveys of ``--train-seeds`` (tuning seeds only: a validation seed, 1000-1011, is refused)
into ``WORK``, trains a 0.23 M-parameter encoder-decoder (four stride-2 stages, dilated context, skip
connections) for ``--iterations`` steps of 12 photos (about 20 min on 2 cores) with cross-entropy on the true building labels, under
photometric augmentation (channel gains, contrast, saturation, gamma, blur, noise) and scale-crop / flip,
then exports it to the ONNX contract of ``OnnxSemanticSegmenter`` (``bim_align/priors/segmentation.py``):
input ``image`` float32 [1,3,240,320], RGB / 255 normalised with the ImageNet mean / std; output ``logits``
[1,2,120,160], class 0 "not building", class 1 "building". Beside it it writes ``<out>.classes.json`` and
``<out>.card.json`` (seeds, iterations, wall time, the IoU on the held-out tuning seeds ``--eval-seeds``).

The surface M0 uses it as a gate (``priors.surface_gate_model``, ``bim_align/priors/surface.py``): the
building cloud's model keeps a pixel only where this network does not call it clearly not building. Torch is
needed here only; the pipeline runs the exported file with onnxruntime.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)
SIZE = (240, 320)
CLASSES = {0: "not building, sky, ground, tree, car, container, crane, fence, scaffold", 1: "building"}


def make_net(widths: tuple[int, int, int, int] = (16, 32, 48, 64)):
    import torch
    import torch.nn.functional as F
    from torch import nn

    def block(i: int, o: int, s: int = 1, d: int = 1):
        return nn.Sequential(
            nn.Conv2d(i, o, 3, s, d, dilation=d, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True)
        )

    class ZooBuildingNet(nn.Module):
        def __init__(self, c=widths):
            super().__init__()
            self.e1 = nn.Sequential(block(3, c[0], 2), block(c[0], c[0]))
            self.e2 = nn.Sequential(block(c[0], c[1], 2), block(c[1], c[1]))
            self.e3 = nn.Sequential(block(c[1], c[2], 2), block(c[2], c[2]))
            self.e4 = nn.Sequential(block(c[2], c[3], 2), block(c[3], c[3], d=2), block(c[3], c[3], d=4))
            self.d3 = block(c[3] + c[2], c[2])
            self.d2 = block(c[2] + c[1], c[1])
            self.d1 = block(c[1] + c[0], c[0])
            self.head = nn.Conv2d(c[0], 2, 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            def up(t, r):
                return F.interpolate(t, size=r.shape[-2:], mode="bilinear", align_corners=False)

            a = self.e1(x)
            b = self.e2(a)
            c = self.e3(b)
            d = self.e4(c)
            c = self.d3(torch.cat([up(d, c), c], 1))
            b = self.d2(torch.cat([up(c, b), b], 1))
            a = self.d1(torch.cat([up(b, a), a], 1))
            return self.head(a)  # [N,2,H/2,W/2]

    return ZooBuildingNet()


def load_images(survey_dirs: list[Path]) -> tuple[np.ndarray, np.ndarray]:
    """(RGB uint8 [N,240,320,3], building labels uint8 [N,240,320]) of the surveys' photos."""
    from bim_align.synthetic import load_survey

    h, w = SIZE
    X, Y = [], []
    for d in survey_dirs:
        sv = load_survey(d)
        b = sv.label_id("building")
        for name in sv.image_names:
            im = cv2.cvtColor(cv2.imread(str(sv.images_dir / name)), cv2.COLOR_BGR2RGB)
            lab = sv.labels(name)
            if im.shape[:2] != (h, w):
                im = cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA)
                lab = cv2.resize(lab, (w, h), interpolation=cv2.INTER_NEAREST)
            X.append(im)
            Y.append((lab == b).astype(np.uint8))
    return np.stack(X), np.stack(Y)


def augment(im: np.ndarray, y: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    h, w = SIZE
    s = rng.uniform(1.0, 1.6)
    ch, cw = int(h / s), int(w / s)
    i, j = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
    im = cv2.resize(im[i : i + ch, j : j + cw], (w, h), interpolation=cv2.INTER_LINEAR)
    y = cv2.resize(y[i : i + ch, j : j + cw], (w, h), interpolation=cv2.INTER_NEAREST)
    if rng.random() < 0.5:
        im, y = im[:, ::-1], y[:, ::-1]
    x = im.astype(np.float32) / 255
    x = x * rng.uniform(0.8, 1.2, 3) * rng.uniform(0.7, 1.3)
    m = x.mean()
    x = (x - m) * rng.uniform(0.7, 1.3) + m
    g = x.mean(2, keepdims=True)
    x = g + (x - g) * rng.uniform(0.5, 1.5)
    x = np.clip(x, 0, 1) ** rng.uniform(0.7, 1.4)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.2))
    x = x + rng.normal(0, rng.uniform(0, 0.03), x.shape).astype(np.float32)
    return np.clip(x, 0, 1).astype(np.float32), np.ascontiguousarray(y)


def _tensor(x: np.ndarray):
    import torch

    return torch.from_numpy(((x - MEAN) / STD).transpose(0, 3, 1, 2).copy())


def mean_iou(net, X: np.ndarray, Y: np.ndarray) -> float:
    """Mean per-image IoU of the network's building mask (logit 1 > logit 0) with the labels."""
    import torch
    import torch.nn.functional as F

    from bim_align.priors.masks import iou

    was_training = net.training
    net.eval()
    ious = []
    with torch.no_grad():
        for k in range(0, len(X), 16):
            lg = net(_tensor(X[k : k + 16].astype(np.float32) / 255))
            lg = F.interpolate(lg, size=SIZE, mode="bilinear", align_corners=False)
            for p, t in zip((lg[:, 1] > lg[:, 0]).numpy(), Y[k : k + 16].astype(bool)):
                ious.append(iou(p, t))
    net.train(was_training)
    return float(np.mean(ious)) if ious else float("nan")


def train(
    X: np.ndarray,
    Y: np.ndarray,
    iterations: int,
    batch: int = 12,
    lr: float = 3e-3,
    seed: int = 0,
    log=print,
):
    """The trained network (eval mode) after ``iterations`` steps (cosine learning rate), and its wall time.
    Deterministic given the photos and ``seed`` (one torch thread count)."""
    import torch
    import torch.nn.functional as F

    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    net = make_net()
    opt = torch.optim.AdamW(net.parameters(), lr, weight_decay=1e-4)
    t0 = time.perf_counter()
    for it in range(1, iterations + 1):
        idx = rng.integers(0, len(X), batch)
        pairs = [augment(X[i], Y[i], rng) for i in idx]
        x = _tensor(np.stack([a for a, _ in pairs]))
        y = torch.from_numpy(np.stack([b for _, b in pairs])).long()
        frac = (it - 1) / iterations
        for g in opt.param_groups:
            g["lr"] = lr * 0.5 * (1 + np.cos(np.pi * frac))
        lg = F.interpolate(net(x), size=SIZE, mode="bilinear", align_corners=False)
        loss = F.cross_entropy(lg, y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if it % 100 == 0:
            log(f"iteration {it}, {time.perf_counter() - t0:.0f} s, loss {loss.item():.4f}")
    net.eval()
    return net, time.perf_counter() - t0


def export(net, out: Path) -> None:
    """``out`` (.onnx) and ``out.classes.json``, checked with the M0 stage's own ONNX loader."""
    import torch

    from bim_align.priors.segmentation import OnnxSemanticSegmenter

    out.parent.mkdir(parents=True, exist_ok=True)
    net.eval()
    torch.onnx.export(
        net,
        torch.zeros(1, 3, *SIZE),
        str(out),
        input_names=["image"],
        output_names=["logits"],
        opset_version=17,
        dynamo=False,
    )
    classes = out.with_suffix(".classes.json")
    classes.write_text(json.dumps({str(k): v for k, v in CLASSES.items()}, indent=1) + "\n")
    seg = OnnxSemanticSegmenter(out, classes, ["sky"])
    img = np.random.default_rng(0).integers(0, 255, (*SIZE, 3), dtype=np.uint8)
    with torch.no_grad():
        ref = net(_tensor(img[None].astype(np.float32) / 255)).numpy()[0]
    got = seg.logits(img)
    if not np.allclose(got, ref, atol=1e-3):
        raise SystemExit(f"the exported {out} differs from torch by {np.abs(got - ref).max():.2e}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/zoo_seg"))
    ap.add_argument("--train-seeds", type=int, nargs="+", default=list(range(12, 72)))
    ap.add_argument("--eval-seeds", type=int, nargs="*", default=[0, 1, 4, 6, 7])
    ap.add_argument("--iterations", type=int, default=1500)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("bim_align/priors/models/zoo_building.onnx"))
    args = ap.parse_args(argv)

    import torch

    from bim_align.synthetic.zoo import generate_zoo_survey, split_of

    bad = [s for s in [*args.train_seeds, *args.eval_seeds] if split_of(s) != "tuning"]
    if bad:
        ap.error(f"seeds {bad} are not tuning seeds: the validation split is never trained or tuned on")
    if set(args.train_seeds) & set(args.eval_seeds):
        ap.error("a seed is in both --train-seeds and --eval-seeds")
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    dirs: dict[int, Path] = {}
    for s in [*args.train_seeds, *args.eval_seeds]:
        d = args.work / f"zoo{s}"
        if not (d / "site.json").is_file():
            generate_zoo_survey(d, s)
        dirs[s] = d
    t_gen = time.perf_counter() - t0
    X, Y = load_images([dirs[s] for s in args.train_seeds])
    print(
        f"{len(X)} training photos from {len(args.train_seeds)} surveys ({t_gen:.0f} s to generate)",
        flush=True,
    )
    net, wall = train(X, Y, args.iterations, log=lambda m: print(m, flush=True))
    card = {
        "train_seeds": args.train_seeds,
        "eval_seeds": args.eval_seeds,
        "photos": len(X),
        "iterations": args.iterations,
        "batch": 12,
        "train_wall_s": round(wall),
        "parameters": sum(p.numel() for p in net.parameters()),
        "input": [1, 3, *SIZE],
        "classes": CLASSES,
    }
    if args.eval_seeds:
        Xe, Ye = load_images([dirs[s] for s in args.eval_seeds])
        card["eval_iou"] = mean_iou(net, Xe, Ye)
        print(f"held-out tuning IoU {card['eval_iou']:.3f}", flush=True)
    export(net, args.out)
    args.out.with_suffix(".card.json").write_text(json.dumps(card, indent=1) + "\n")
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
