"""Draw docs/sample_n16.png: slices of a shipped sample, true and tracked centres, radii along z.

    python scripts/make_readme_figure.py
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import warnings  # noqa: E402

from ctbundle import PhantomTruth, read_volume  # noqa: E402
from ctbundle.track import track_volume  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    path = ROOT / "sample_volumes" / "n16_theta720.tif"
    vol = read_volume(path)
    truth = PhantomTruth.load(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tracks = track_volume(vol.data, vol.voxel_size_mm, n_filaments=16).tracks
    z0, z1 = truth.bundle_z_vox
    picks = [("fan-out", 8), ("bundle end", int(z0) + 3), ("bundle centre", int(round((z0 + z1) / 2)))]
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.6), gridspec_kw={"width_ratios": [1, 1, 1, 1.25]})
    for ax, (label, k) in zip(axes, picks):
        ax.imshow(vol.data[k], cmap="gray")
        c = truth.centres[truth.centres.z == k]
        t = tracks[tracks.z == k]
        ax.plot(c.x, c.y, "r+", ms=7, label="true centre")
        ax.plot(t.x, t.y, "cx", ms=5, label="tracked")
        ax.set_title(f"{label}: slice z={k}")
        ax.set_axis_off()
    axes[0].legend(loc="lower left", fontsize=7)
    ax = axes[3]
    dz = truth.voxel_size_mm[0]
    for _, track in truth.centres.groupby("filament"):
        ax.plot(track.z * dz, track.r_mm, lw=0.8)
    ax.axvspan(z0 * dz, z1 * dz, color="0.9", zorder=0, label="bundle (truth)")
    ax.set_xlabel("z (mm)")
    ax.set_ylabel("r_i (mm)")
    ax.set_title("true r_i(z), n = 16, theta = 720 deg")  # the measured profiles: figures/radii.png of analyze
    ax.legend(loc="upper center", fontsize=8)
    fig.tight_layout()
    out = ROOT / "docs" / "sample_n16.png"
    fig.savefig(out, dpi=90)
    print(out)


if __name__ == "__main__":
    main()
