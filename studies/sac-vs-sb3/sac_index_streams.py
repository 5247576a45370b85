"""The two checks behind the SAC comparison's index-stream rows (docs/benchmarks.md):

1. ``np.random.seed(s)`` and ``torch.manual_seed(s)`` start the same MT19937 sequence (torch's
   64-bit ``randint`` returns numpy's raw 32-bit outputs 2 and 4, ...), so sb3, which seeds both
   with one integer, draws its minibatch indices and its policy noise from one sequence;
2. the minibatch indices are uniform whichever generator draws them: over buffers of 100 to
   30,000 transitions, the mean of index / size and the share drawn from the newest 1,000
   transitions (relative to their share of the buffer), for our PCG64 ``Generator.integers`` and
   numpy's Mersenne Twister ``randint``.

    .venv/bin/python studies/sac-vs-sb3/sac_index_streams.py
"""

from __future__ import annotations

import numpy as np
import torch


def same_sequence(seed: int = 3, n: int = 5) -> bool:
    raw = np.random.RandomState(seed).randint(0, 2**32, size=2 * n, dtype=np.uint64)
    torch.manual_seed(seed)
    return torch.randint(0, 2**32, (n,), dtype=torch.int64).tolist() == raw[1::2].astype(np.int64).tolist()


def uniformity(draw, sizes=range(100, 30_000, 7), batch: int = 256) -> tuple[float, float]:
    mean, recent = [], []
    for n in sizes:
        idx = draw(n, batch)
        mean.append((idx / n).mean())
        recent.append((idx >= n - 1000).mean() * n / min(n, 1000))
    return float(np.mean(mean)), float(np.mean(recent))


def main() -> int:
    print("numpy's and torch's MT19937 under one seed give one sequence:", same_sequence())
    pcg = np.random.default_rng(np.random.SeedSequence([0, 0x5AFE]))
    mt = np.random.RandomState(0)
    for name, draw in (("PCG64 Generator.integers", lambda n, b: pcg.integers(0, n, size=b)),
                       ("MT19937 RandomState.randint", lambda n, b: mt.randint(0, n, size=b))):
        m, r = uniformity(draw)
        print(f"{name}: mean index/size {m:.4f} (uniform: 0.5), newest 1,000 drawn at {r:.3f} of their share")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
