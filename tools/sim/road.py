"""Road profiles: ISO 8608 random roads per wheel track (left/right coherent), kerbs, bumps.

ISO 8608 displacement PSD: G_d(n) = G_d(n0) (n / n0)^-w, n0 = 0.1 cycle/m, w = 2, with the
class geometric means G_d(n0) = 16e-6 (A), 64e-6 (B), 256e-6 (C), 1024e-6 (D) m^3. Profiles are
synthesised as sums of harmonics with random phases (inverse FFT), one-sided PSD preserved.
Left/right coherence: Z_R(n) = c(n) Z_L(n) + sqrt(1 - c^2) Z_ind(n), c(n) = exp(-2 pi n t / 4)
(long waves common to both tracks, short ones independent), so both tracks keep the class PSD.
"""

from __future__ import annotations

import numpy as np

ISO8608 = {"A": 16e-6, "B": 64e-6, "C": 256e-6, "D": 1024e-6}
N0 = 0.1


def iso8608_track(rng: np.random.Generator, n_pts: int, ds: float, gd0: float,
                  n_min: float = 0.011, n_max: float = 5.0, waviness: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Two independent spectra (complex, rfft layout) scaled to the ISO PSD; returns (Z1, Z2)."""
    n = np.fft.rfftfreq(n_pts, ds)
    dn = n[1] - n[0]
    psd = np.zeros_like(n)
    band = (n >= n_min) & (n <= n_max)
    psd[band] = gd0 * (n[band] / N0) ** (-waviness)
    amp = np.sqrt(2.0 * psd * dn)  # amplitude of each harmonic
    z = []
    for _ in range(2):
        ph = rng.uniform(0, 2 * np.pi, n.size)
        z.append(amp * np.exp(1j * ph) * n_pts / 2.0)
    return n, z[0], z[1]


def road_pair(rng: np.random.Generator, length: float, ds: float, road_class: str | None, track: float,
              scale: float = 1.0, kerbs: int = 0, bumps: int = 0, run_in: float = 25.0) -> tuple[np.ndarray, np.ndarray]:
    """Left and right road height along the travelled distance [m] (grid 0, ds, ...).

    Flat (zeros) over the first `run_in` metres so every segment starts on level ground.
    """
    n_pts = int(np.ceil(length / ds)) + 2
    n_pts += n_pts % 2
    zl = np.zeros(n_pts)
    zr = np.zeros(n_pts)
    if road_class is not None:
        n, z1, z2 = iso8608_track(rng, n_pts, ds, ISO8608[road_class] * scale)
        c = np.exp(-2 * np.pi * n * track / 4.0)
        zl = np.fft.irfft(z1, n_pts)
        zr = np.fft.irfft(c * z1 + np.sqrt(1 - c * c) * z2, n_pts)
    s = np.arange(n_pts) * ds
    for _ in range(kerbs):  # kerb strike on one side: 25-40 mm, 1.5-3 m long, smooth ramps
        s0, ln, h = rng.uniform(run_in + 10, length - 10), rng.uniform(1.5, 3.0), rng.uniform(0.025, 0.04)
        prof = h * np.clip(np.minimum(s - s0, s0 + ln - s) / 0.3, 0, 1)
        if rng.random() < 0.5:
            zl = zl + prof
        else:
            zr = zr + prof
    for _ in range(bumps):  # transverse bump (both tracks) or pothole
        s0, ln = rng.uniform(run_in + 10, length - 10), rng.uniform(0.4, 1.2)
        h = rng.choice([1.0, -0.6]) * rng.uniform(0.015, 0.04)
        prof = h * np.where(np.abs(s - s0) < ln / 2, np.cos(np.pi * (s - s0) / ln) ** 2, 0.0)
        zl, zr = zl + prof, zr + prof * rng.uniform(0.6, 1.0)
    ramp = np.clip((s - run_in) / 10.0, 0.0, 1.0)
    return zl * ramp, zr * ramp


def psd_slope(z: np.ndarray, ds: float, n_lo: float = 0.05, n_hi: float = 2.0) -> tuple[float, float]:
    """Fitted log-log slope of the one-sided PSD and G_d(n0) (for the ISO 8608 test)."""
    nseg = 4096
    segs = [z[i:i + nseg] for i in range(0, len(z) - nseg + 1, nseg // 2)]
    win = np.hanning(nseg)
    p = np.mean([np.abs(np.fft.rfft((sg - sg.mean()) * win)) ** 2 for sg in segs], 0)
    p *= 2 * ds / (win ** 2).sum()
    n = np.fft.rfftfreq(nseg, ds)
    sel = (n >= n_lo) & (n <= n_hi)
    k, c = np.polyfit(np.log(n[sel]), np.log(p[sel]), 1)
    return float(k), float(np.exp(c + k * np.log(N0)))
