"""forcing's documented seeded RNG (`src/rng.rs`), so a seed means the same
window indices, levels and noise here as in the engine: xoshiro256++
(Blackman & Vigna) with its state filled by SplitMix64 from the 64-bit seed;
uniforms from the top 53 bits of a draw; unbiased integers by rejection;
standard normals by Box–Muller, both values of a pair used in order (cos
first, then sin)."""

from __future__ import annotations

import math

import numpy as np

_M = (1 << 64) - 1


def _rotl(x: int, k: int) -> int:
    return ((x << k) | (x >> (64 - k))) & _M


class Rng:
    def __init__(self, seed: int):
        z = seed & _M
        s = []
        for _ in range(4):
            z = (z + 0x9E3779B97F4A7C15) & _M
            x = z
            x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M
            x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M
            s.append(x ^ (x >> 31))
        self.s = s
        self.spare = None

    def state(self):
        """The xoshiro words and the cached second normal of a pair, as
        forcing's training states save them."""
        return list(self.s), self.spare

    @classmethod
    def from_state(cls, s, spare) -> Rng:
        r = cls.__new__(cls)
        r.s = [int(v) & _M for v in s]
        r.spare = spare
        return r

    def next_u64(self) -> int:
        s = self.s
        out = (_rotl((s[0] + s[3]) & _M, 23) + s[0]) & _M
        t = (s[1] << 17) & _M
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = _rotl(s[3], 45)
        return out

    def uniform(self) -> float:
        """Uniform in [0, 1)."""
        return (self.next_u64() >> 11) * (1.0 / (1 << 53))

    def below(self, n: int) -> int:
        """Uniform integer in 0..n (n > 0), by rejection so it is unbiased."""
        zone = _M - _M % n
        while True:
            v = self.next_u64()
            if v < zone:
                return v % n

    def normal(self) -> float:
        if self.spare is not None:
            v, self.spare = self.spare, None
            return v
        # 1 − u lies in (0, 1], so the log is finite.
        r = math.sqrt(-2.0 * math.log(1.0 - self.uniform()))
        theta = 2.0 * math.pi * self.uniform()
        self.spare = r * math.sin(theta)
        return r * math.cos(theta)

    def normals(self, n: int) -> np.ndarray:
        """n standard normals rounded to f32, in draw order (`fill_normal`)."""
        return np.array([self.normal() for _ in range(n)], dtype=np.float64).astype(np.float32)
