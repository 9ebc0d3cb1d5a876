"""The accuracy of a product against the simulator's truth: the one implementation.

`Accuracy` reduces the product minus the truth block by block over the valid pulses (bounded
memory, as the rest of the report); `compare` is the same reduction over two files, for the demo,
the studies and the tests; `format_report` prints it. The report's accuracy table and
``truth_*.png`` come from the same `Accuracy` object, filled during the report's one pass over
``baseline.h5``.
"""

from __future__ import annotations

import numpy as np

from pipeline.report import stats

ARCSEC = np.pi / 180 / 3600


class TruthMismatch(ValueError):
    """The truth does not fit the product (other pulses, missing datasets)."""


class Accuracy:
    """The accuracy of the product against the simulator truth, block by block.

    Counts and sums over the valid pulses (exact; medians: the product's, see `stats.Median`),
    plus the series of truth_errors.png and the error/sigma moments and samples of
    truth_normalized.png. `block` is called per block of pulses by `pulses.scan_pulses`;
    `result` gives the numbers (`compare`'s).
    """

    _PAIRED = (
        "baseline/length",
        "baseline/roll_angle",
        "antenna1/position_ecef",
        "antenna2/position_ecef",
        "antenna1/attitude_body",
        "antenna2/attitude_body",
    )

    def __init__(self, f, g):
        if "pulse/time" not in g:
            raise TruthMismatch("'pulse/time' not in the truth")
        if g["pulse/time"].shape != f["pulse/time"].shape:
            raise TruthMismatch("product and truth have different pulse times")
        self.f, self.g = f, g
        self.m = {k: stats.Moments() for k in ("eL", "er", "zL", "zr", "e1", "e2", "a1", "a2")}
        # error / sigma of the valid pulses (finite): moments and a sample for the histogram
        self.z = {
            "length": (stats.Moments(centred=True), stats.Median(stats.HIST_CAP)),
            "roll angle": (stats.Moments(centred=True), stats.Median(stats.HIST_CAP)),
        }
        self.nan = dict.fromkeys(("length_sigma", "roll_sigma", "height"), 0)
        self.S = None

    def datasets(self):
        return [self.g["pulse/time"]] + [h[k] for k in self._PAIRED for h in (self.f, self.g) if k in h]

    def series(self, bins):
        self.S = {
            k: stats.Series(bins)
            for k in ("sL", "sr", "eL", "er", "e1x", "e1y", "e1z", "e1n", "e2x", "e2y", "e2z", "e2n")
        }

    def block(self, a, b, t, v, cols, ix):
        from scipy.spatial.transform import Rotation

        if np.any(self.g["pulse/time"][a:b] != t):
            raise TruthMismatch("product and truth have different pulse times")
        if not v.any() and self.S is None:
            return

        def col(h, name):
            if name not in h:
                raise TruthMismatch(f"'{name}' not in the {'truth' if h is self.g else 'product'}")
            return h[name][a:b]

        try:
            L, r = col(self.f, "baseline/length"), col(self.f, "baseline/roll_angle")
            sL, sr = col(self.f, "baseline/length_sigma"), col(self.f, "baseline/roll_angle_sigma")
            eL, er = L - col(self.g, "baseline/length"), r - col(self.g, "baseline/roll_angle")
            E = {k: col(self.f, f"antenna{k}/position_ecef") - col(self.g, f"antenna{k}/position_ecef") for k in (1, 2)}
        except TruthMismatch:
            if v.any():
                raise
            return  # as compare: nothing is compared without a valid pulse
        self.m["eL"].add(eL[v])
        self.m["er"].add(er[v])
        self.m["zL"].add(eL[v] / sL[v])
        self.m["zr"].add(er[v] / sr[v])
        self.nan["length_sigma"] += int(np.count_nonzero(np.isnan(sL[v])))
        self.nan["roll_sigma"] += int(np.count_nonzero(np.isnan(sr[v])))
        if "height" in cols:
            self.nan["height"] += int(np.count_nonzero(np.isnan(cols["height"][v])))
        for name, e, s in (("length", eL, sL), ("roll angle", er, sr)):
            z = (e / s)[v]
            z = z[np.isfinite(z)]
            self.z[name][0].add(z)
            self.z[name][1].add(z)
        for k in (1, 2):
            self.m[f"e{k}"].add(np.linalg.norm(E[k][v], axis=1))
            if v.any():
                dq = (
                    Rotation.from_quat(col(self.f, f"antenna{k}/attitude_body")[v])
                    * Rotation.from_quat(col(self.g, f"antenna{k}/attitude_body")[v]).inv()
                )
                self.m[f"a{k}"].add(dq.magnitude())
        if self.S is not None:
            S = self.S
            S["sL"].add(t, 1e3 * sL, ix)
            S["sr"].add(t, sr / ARCSEC, ix)
            S["eL"].add(t, 1e3 * eL, ix)
            S["er"].add(t, er / ARCSEC, ix)
            for k in (1, 2):
                for j, axis in enumerate("xyz"):
                    S[f"e{k}{axis}"].add(t, 1e3 * E[k][:, j], ix)
                S[f"e{k}n"].add(t, 1e3 * np.linalg.norm(E[k], axis=1), ix)

    def result(self, P) -> dict:
        out = {"pulses": P["n"], "valid": P["valid"]}
        if not P["valid"]:
            return out
        m = self.m
        out["length_rms_mm"] = 1e3 * m["eL"].rms
        out["length_bias_mm"] = 1e3 * m["eL"].mean
        out["roll_rms_arcsec"] = m["er"].rms / ARCSEC
        out["roll_bias_arcsec"] = m["er"].mean / ARCSEC
        out["length_error_over_sigma_rms"] = m["zL"].rms
        out["roll_error_over_sigma_rms"] = m["zr"].rms
        if "height" not in P["med"]:
            raise TruthMismatch("'baseline/height_error' not in the product")
        # np.median over the valid pulses, as compare: NaN if any is NaN
        med = {k: float("nan") if self.nan[k] else P["med"][k].value() for k in self.nan}
        out["length_sigma_median_mm"] = 1e3 * med["length_sigma"]
        out["roll_sigma_median_arcsec"] = med["roll_sigma"] / ARCSEC
        out["height_error_median_m"] = med["height"]
        for k in (1, 2):
            out[f"antenna{k}_ecef_rms_mm"] = 1e3 * m[f"e{k}"].rms
            out[f"antenna{k}_attitude_rms_arcsec"] = m[f"a{k}"].rms / ARCSEC
        return out


def compare(baseline_path, truth_path) -> dict:
    """Error statistics of ``baseline.h5`` against ``truth.h5`` (valid pulses only).

    The report's reduction (`Accuracy`, in blocks of rows: bounded memory) without its figures.

    Returns
    -------
    dict
        ``pulses``, ``valid`` and, with a valid pulse: RMS and bias of the length and roll errors
        (mm, arcsec), RMS of error/sigma, the medians of the sigmas and of the predicted height
        error, and per antenna the RMS of the ECEF position error norm (mm) and of the attitude
        error angle (arcsec).

    Raises
    ------
    TruthMismatch (a ValueError)
        Product and truth have other pulse times, or a dataset is missing.
    """
    import h5py

    from pipeline.report.pulses import product_meta, scan_pulses

    with h5py.File(baseline_path, "r") as f, h5py.File(truth_path, "r") as g:
        _, bits = product_meta(f)
        return scan_pulses(f, bits, g, plots=False)["truth"]


def format_report(stats: dict) -> str:
    """Human-readable lines of :func:`compare`'s result."""
    if "length_rms_mm" not in stats:
        return f"{stats['valid']} of {stats['pulses']} pulses valid: nothing to compare"
    s = stats
    return "\n".join(
        [
            f"pulses valid            {s['valid']} of {s['pulses']}",
            f"baseline length error   RMS {s['length_rms_mm']:.4f} mm  (bias {s['length_bias_mm']:+.4f} mm; "
            f"median sigma {s['length_sigma_median_mm']:.4f} mm; "
            f"RMS error/sigma {s['length_error_over_sigma_rms']:.2f})",
            f"roll angle error        RMS {s['roll_rms_arcsec']:.3f} arcsec  (bias {s['roll_bias_arcsec']:+.3f}; "
            f"median sigma {s['roll_sigma_median_arcsec']:.3f} arcsec; "
            f"RMS error/sigma {s['roll_error_over_sigma_rms']:.2f})",
            *(
                f"antenna {k} ECEF position RMS {s[f'antenna{k}_ecef_rms_mm']:.4f} mm, "
                f"attitude RMS {s[f'antenna{k}_attitude_rms_arcsec']:.1f} arcsec"
                for k in (1, 2)
            ),
            f"predicted height error  median {s['height_error_median_m']:.4f} m",
        ]
    )
