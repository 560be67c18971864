#!/usr/bin/env python3
"""A stereo camera's depth errors, measured against the same frames in clean depth.

    python infer/bench/stereo_model.py CLEAN.mcap STEREO.mcap [CLEAN.mcap STEREO.mcap ...]

Each pair is one scene recorded twice, with the same seed: once with clean depth, once by a
stereo camera (`mp-datasets generate --no-noise` and `--no-noise --stereo-depth` with one
seed, or ../policy-dev and ../policy-dev-stereo's episodes of one name). Frames are paired
by topic and stamp. Reported over all pairs, per camera topic:

- holes: share of the clean readings that the stereo camera has none for;
- noise: the robust σ of (stereo - clean) on surfaces away from depth edges, in mm and as
  disparity error σ_d = σ_z f B / z² (px, B = 95 mm), its median (a bias), and its
  correlation along a row at lags of 1, 2, 4 and 8 px (how wavy rather than speckled);
- edge spread: of the farther surface's pixels at Chebyshev distance r from a nearer
  surface (2 cm or more nearer), the share the stereo camera gives the nearer depth;
- thin parts lost: of the nearer surface's pixels, by the width of their run along the
  row, the share given the farther depth or none.

These are what a front end has to undo, so a simulator's stereo model is only a fair
yardstick when its numbers are at least the rig's.
"""
import collections, struct, sys

import numpy as np
from mcap.reader import make_reader

BASELINE = 0.095
JUMP = 0.02


def images(path):
    """(topic, log_time) -> depth in metres, and topic -> fx."""
    out, fx = {}, {}
    with open(path, "rb") as f:
        for sch, ch, m in make_reader(f).iter_messages():
            if sch.name == "sensor_msgs/msg/CameraInfo" and ch.topic not in fx:
                fx[ch.topic.rsplit("/color/", 1)[0]] = camera_fx(m.data)
            if sch.name != "sensor_msgs/msg/Image" or "depth" not in ch.topic:
                continue
            out[(ch.topic.split("/")[1], m.log_time)] = depth_image(m.data)
    return out, fx


class Cdr:
    def __init__(self, b):
        self.b, self.o = b, 4

    def align(self, n):
        self.o += (-(self.o - 4)) % n

    def u32(self):
        self.align(4)
        (v,) = struct.unpack_from("<I", self.b, self.o)
        self.o += 4
        return v

    def string(self):
        n = self.u32()
        s = self.b[self.o : self.o + n - 1].decode()
        self.o += n
        return s

    def f64(self):
        self.align(8)
        (v,) = struct.unpack_from("<d", self.b, self.o)
        self.o += 8
        return v


def header(c):
    c.u32(), c.u32()
    c.string()


def depth_image(b):
    c = Cdr(b)
    header(c)
    h, w = c.u32(), c.u32()
    enc = c.string()
    c.o += 1  # is_bigendian
    step = c.u32()
    n = c.u32()
    data = np.frombuffer(c.b[c.o : c.o + n], dtype=np.uint8)
    if enc == "16UC1":
        return data.view("<u2").reshape(h, step // 2)[:, :w].astype(np.float32) / 1000.0
    if enc == "32FC1":
        d = data.view("<f4").reshape(h, step // 4)[:, :w].astype(np.float32)
        return np.where(np.isfinite(d), d, 0.0)
    raise SystemExit(f"depth encoding {enc} not handled")


def camera_fx(b):
    c = Cdr(b)
    header(c)
    c.u32(), c.u32()
    c.string()
    n = c.u32()
    for _ in range(n):
        c.f64()
    return c.f64()  # K[0]; K is a fixed array, without a length


def chebyshev_to_near(near, rmax):
    """Per pixel, the Chebyshev distance (1..rmax) to the nearest `near` pixel, else 0."""
    h, w = near.shape
    dist = np.zeros((h, w), np.int8)
    grown = near.copy()
    for r in range(1, rmax + 1):
        g = np.zeros_like(grown)
        p = np.pad(grown, 1)
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                g |= p[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]
        dist[g & ~grown] = r
        grown = g
    return dist


def run_widths(near):
    """Per pixel of `near`, the length of its run along the row."""
    h, w = near.shape
    out = np.zeros((h, w), np.int32)
    for v in range(h):
        row = near[v]
        u = 0
        while u < w:
            if not row[u]:
                u += 1
                continue
            e = u
            while e < w and row[e]:
                e += 1
            out[v, u:e] = e - u
            u = e
    return out


def main():
    args = sys.argv[1:]
    if not args or len(args) % 2:
        raise SystemExit(__doc__)
    acc = collections.defaultdict(lambda: collections.defaultdict(list))
    for clean_path, stereo_path in zip(args[::2], args[1::2]):
        clean, fx = images(clean_path)
        stereo, _ = images(stereo_path)
        for key, c in clean.items():
            s = stereo.get(key)
            if s is None or s.shape != c.shape:
                continue
            cam = key[0]
            f = fx.get("/" + cam, 0.0)
            a = acc[cam]
            valid = c > 0
            a["holes"].append((valid & (s <= 0)).sum() / max(valid.sum(), 1))
            # Depth edges in the clean image: a pixel with a neighbour 2 cm nearer.
            cz = np.where(valid, c, np.inf)
            p = np.pad(cz, 3, constant_values=np.inf)
            h, w = c.shape
            nmin = np.full_like(cz, np.inf)
            nmax = np.zeros_like(cz)
            for dv in range(-3, 4):
                for du in range(-3, 4):
                    q = p[3 + dv : 3 + dv + h, 3 + du : 3 + du + w]
                    nmin = np.minimum(nmin, q)
                    nmax = np.maximum(nmax, np.where(np.isfinite(q), q, 0))
            interior = valid & (s > 0) & (nmax - nmin < 0.01)
            e = (s - c)[interior]
            a["err"].append(e)
            if f > 0:
                a["sd"].append(e * f * BASELINE / c[interior] ** 2)
            # Correlation along rows of the error on interior runs.
            err = np.where(interior, s - c, np.nan)
            for lag in (1, 2, 4, 8):
                x, y = err[:, :-lag].ravel(), err[:, lag:].ravel()
                ok = np.isfinite(x) & np.isfinite(y)
                if ok.sum() > 100:
                    x, y = x[ok] - np.median(x[ok]), y[ok] - np.median(y[ok])
                    a[f"corr{lag}"].append(float((x * y).mean() / max(np.sqrt((x * x).mean() * (y * y).mean()), 1e-12)))
            # Far pixels beside a nearer surface: distance to it, and does stereo take it?
            # A pixel is "near" if its clean depth is at least JUMP less than the table's
            # local depth; use the 7x7 max as the far reference.
            near = valid & (cz < nmax - JUMP)
            dist = chebyshev_to_near(near, 4)
            for r in range(1, 5):
                far = valid & (dist == r) & (cz > nmin + JUMP)
                if far.sum() == 0:
                    continue
                took = far & (s > 0) & (s < c - JUMP / 2)
                a[f"spread{r}"].append((took.sum(), far.sum()))
                a[f"hole{r}"].append(((far & (s <= 0)).sum(), far.sum()))
            widths = run_widths(near)
            for lo, hi in ((1, 2), (3, 4), (5, 6), (7, 10), (11, 10**6)):
                m = near & (widths >= lo) & (widths <= hi)
                if m.sum() == 0:
                    continue
                lost = m & ((s <= 0) | (s > c + JUMP / 2))
                a[f"thin{lo}"].append((lost.sum(), m.sum()))
    cols = ["holes", "σ mm", "σ_d px", "bias mm", "corr 1/2/4/8", "spread r=1..4", "lost, width 1-2/3-4/5-6/7-10/11+"]
    print(" | ".join(["camera"] + cols))
    for cam, a in sorted(acc.items()):
        e = np.concatenate(a["err"]) if a["err"] else np.zeros(1)
        sd = np.concatenate(a["sd"]) if a["sd"] else np.zeros(1)
        # Depth is often whole millimetres, so a MAD would read the quantum: the RMS
        # of the errors under 2 cm instead.
        mad = lambda x, lim: float(np.sqrt(np.mean((x - np.mean(x[np.abs(x) < lim])) ** 2, where=np.abs(x) < lim)))
        share = lambda k: (sum(t for t, _ in a[k]) / max(sum(n for _, n in a[k]), 1)) if a[k] else float("nan")
        corr = "/".join(f"{np.mean(a[f'corr{l}']):.2f}" if a[f"corr{l}"] else "-" for l in (1, 2, 4, 8))
        spread = "/".join(f"{share(f'spread{r}'):.2f}" for r in range(1, 5))
        spread += " (none " + "/".join(f"{share(f'hole{r}'):.2f}" for r in range(1, 5)) + ")"
        thin = "/".join(f"{share(f'thin{lo}'):.2f}" for lo in (1, 3, 5, 7, 11))
        print(f"{cam} | {np.mean(a['holes']):.3f} | {mad(e, 0.02) * 1000:.2f} | {mad(sd, 1.0):.3f} | {np.mean(e[np.abs(e) < 0.02]) * 1000:+.2f} | {corr} | {spread} | {thin}")


if __name__ == "__main__":
    main()
