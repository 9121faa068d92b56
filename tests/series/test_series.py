"""A series of scans: the manifest's checks, the table against per-scan analyze (and radiogram) and the
truth, reuse, failures kept in the table, the same table for 1 and 2 workers, the command line."""

import json

import numpy as np
import pandas as pd
import pytest

from ctbundle.cli import main
from ctbundle.io import write_volume
from ctbundle.phantoms import PhantomTruth
from ctbundle.series import ManifestError, packing_state, read_manifest, run_series
from ctbundle.phantoms import make_phantom_series

pytestmark = pytest.mark.slow  # a Dask cluster per series: about 3 minutes for the file

SCANS = [(4, 60), (4, 120), (4, 720), (8, 720)]  # two hyperboloids, an ordered ring, a disordered bundle


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """The phantoms (coarse voxels: d = 8 px, seconds per scan) and their radiograms, their truth and
    their manifest."""
    folder = tmp_path_factory.mktemp("scans")
    make_phantom_series(folder, SCANS)
    truths = {f"n{n}_t{theta}": PhantomTruth.load(folder / f"n{n}_t{theta}.tif") for n, theta in SCANS}
    truths.update({f"n{n}_t{theta}_side": json.loads((folder / f"n{n}_t{theta}.radiogram.json").read_text())
                   for n, theta in SCANS})
    return folder, truths


@pytest.fixture(scope="module")
def series(scans, tmp_path_factory):
    folder, truths = scans
    out = tmp_path_factory.mktemp("series") / "out"
    table = run_series(folder / "manifest.csv", out, workers=2)
    return folder, truths, out, table


def test_series_table_is_the_per_scan_summaries(series):
    folder, _, out, table = series
    labels = [f"n{n}_t{t}{side}" for n, t in SCANS for side in ("", "_side")]
    assert list(table.label) == labels and (table.status == "done").all()
    saved = pd.read_csv(out / "series.csv")
    assert list(saved.label) == list(table.label)
    for row in table[table.source == "ct"].itertuples():
        summary = json.loads((out / "scans" / row.label / "summary.json").read_text())
        assert row.R_g_mm == summary["central"]["R_g_mm"] and row.tilt_deg == summary["axis"]["tilt_deg"]
        if summary["bundle"]:
            assert row.L_B_mm == summary["bundle"]["length_mm"]
            assert row.omega_rad_per_mm == summary["twist_rate_rad_per_mm"]
        # every scan is analysed as `ctbundle analyze` does: its options reach the scan's run record
        assert summary["run"]["options"]["theta"] == row.theta_deg and summary["run"]["options"]["no_render"]
        assert (out / "scans" / row.label / "report.html").is_file()
    for row in table[table.source == "radiogram"].itertuples():  # measured as `ctbundle radiogram` does
        summary = json.loads((out / "scans" / row.label / "radiogram.json").read_text())
        assert row.regime == summary["regime"] and summary["inputs"]["theta_deg"] == row.theta_deg
        assert row.L_B_mm == summary["bundle_length_mm"] and (out / "scans" / row.label / "radiogram.png").is_file()
        assert np.isnan(row.waist_err_mm) if summary["waist_err_mm"] is None else \
            row.waist_err_mm == summary["waist_err_mm"]
        if row.regime == "hyperboloid" and np.isfinite(row.waist_mm):
            assert row.waist_err_mm > 0


def test_series_measures_the_phantoms(series):
    _, truths, _, table = series
    for row in table[table.source == "ct"].itertuples():
        truth = truths[row.label]
        assert abs(row.R_g_mm / truth.R_g_mm - 1) < 0.02, row.label
        state, _ = packing_state([np.nan], 2.5)
        assert state == "unknown"
        expected = "disordered" if truth.packing == "disordered" else "ring"
        assert row.packing_state == expected, row.label
        if truth.bundled:
            assert row.regime == "bundle"
            assert abs(row.L_B_mm / truth.bundle_length_mm - 1) < 0.05
            assert abs(row.omega_rad_per_mm / truth.twist_rate_rad_per_mm - 1) < 0.02
            assert row.R_B_mm == pytest.approx(row.R_max_mm + row.diameter_mm / 2)
            # every number beside its error bar (the scan's summary.json's)
            assert np.isfinite([row.L_B_err_mm, row.R_g_err_mm, row.contacts_err_per_section, row.phi_mean_err_deg,
                                row.migration_mean_position_err]).all(), row.label
        else:
            assert np.isnan(row.L_B_mm) and "no_bundle" in row.flags and row.regime == "hyperboloid"
            assert np.isnan(row.R_B_mm)  # no bundle, no bundle radius
    # the side views: the waist before contact within 2 %; L_B after within 5 % or flagged (n = 8 at 720
    # deg is 5.3 % long on 2026-12-16, flagged bundle_ends_uncertain: its two readings disagree)
    for row in table[table.source == "radiogram"].itertuples():
        truth = truths[row.label]
        if truth["bundled"]:
            assert row.regime == "bundle", row.label
            assert abs(row.L_B_mm / truth["bundle_length_mm"] - 1) < 0.05 or "bundle_ends_uncertain" in row.flags
            assert abs(row.R_B_mm / truth["bundle_radius_mm"] - 1) < 0.06, row.label
        else:
            assert row.regime == "hyperboloid" and abs(row.waist_mm / truth["waist_mm"] - 1) < 0.02, row.label
            assert abs(row.theta_waist_deg - row.theta_deg) < 2.0 and abs(row.L_mm / truth["length_mm"] - 1) < 0.02


def test_contact_angle_and_the_ring_from_the_series(series):
    _, truths, out, _ = series
    contact = pd.read_csv(out / "contact.csv").set_index("n")
    four = contact.loc[4]
    assert four.scans_before_contact == 2
    assert four.R0_fit_mm == pytest.approx(20.0, rel=0.02)  # the clamp radius: the waist is R_0 cos(theta/2)
    assert four.L0_fit_mm == pytest.approx(110.0, rel=0.01)  # the phantoms' filament length
    # the exact contact of straight filaments, as the phantoms are built: within a degree; the ring
    # closing in the slice (inclination ignored) within five
    assert abs(four.theta_c_deg - truths["n4_t720"].theta_c_deg) < 1.0 and np.isfinite(four.theta_c_se_deg)
    # the error bar holds the diameter's own error, which the scatter of two scans does not: wider, and the
    # truth within 3 of it
    assert four.theta_c_err_deg > four.theta_c_se_deg
    assert abs(four.theta_c_deg - truths["n4_t720"].theta_c_deg) < 3 * four.theta_c_err_deg
    assert abs(four.theta_c_ring_deg - truths["n4_t720"].theta_c_deg) < 5.0
    assert four.no_contact_last_deg == 120 and four.contact_first_deg == 720
    assert four.ring_last_deg == 720 and np.isnan(four.disordered_first_deg)
    eight = contact.loc[8]  # no scan before contact: nothing to fit, said by NaN, not a number made up
    assert eight.scans_before_contact == 0 and np.isnan(eight.theta_c_deg)


def test_a_rerun_reuses_every_scan_and_a_changed_input_is_redone(series):
    folder, _, out, table = series
    stamps = {p: p.stat().st_mtime_ns for p in (out / "scans").glob("*/summary.json")}
    again = run_series(folder / "manifest.csv", out, workers=1)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    pd.testing.assert_frame_equal(again.drop(columns="seconds"), table.drop(columns="seconds"))
    # an option changed in the manifest: that scan, and only it, is analysed again
    text = (folder / "manifest.csv").read_text().replace("n8_t720.tif,8,720,20,", "n8_t720.tif,8,720,21,")
    changed = folder / "changed.csv"
    changed.write_text(text)
    run_series(changed, out, workers=1)
    redone = [p.parent.name for p, t in stamps.items() if p.stat().st_mtime_ns != t]
    assert redone == ["n8_t720"]


@pytest.fixture(scope="module")
def three(series):
    """A manifest of three of the scans (a hyperboloid, its side view, a bundle), beside them (its paths are
    relative to it), and the full series' rows of them: for the tests that run a series again."""
    folder, _, _, full = series
    lines = (folder / "manifest.csv").read_text().splitlines()
    keep = [lines[0]] + [line for line in lines[1:] if line.split(",")[5] in ("n4_t120", "n4_t120_side", "n4_t720")]
    manifest = folder / "three.csv"
    manifest.write_text("\n".join(keep) + "\n")
    return manifest, full.set_index("label").loc[["n4_t120", "n4_t120_side", "n4_t720"]]


def _same_numbers(table, expected):
    assert list(table.label) == list(expected.index) and (table.status == "done").all()
    pd.testing.assert_frame_equal(table.set_index("label").drop(columns="seconds"), expected.drop(columns="seconds"))


def test_one_worker_gives_the_same_table(three, tmp_path):
    manifest, expected = three
    _same_numbers(run_series(manifest, tmp_path / "one", workers=1), expected)


def test_a_failing_scan_is_in_the_table_and_the_others_are_done(scans, tmp_path):
    folder, _ = scans
    write_volume(tmp_path / "empty.tif", np.zeros((40, 64, 64), np.uint8), (0.3, 0.3, 0.3))
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"path,filaments,theta_deg,no_render\n{folder / 'n4_t720.tif'},4,720,true\n"
                        f"empty.tif,4,720,true\n")
    table = run_series(manifest, tmp_path / "out", workers=2)
    assert list(table.status) == ["done", "failed"]
    assert table.error.iloc[1] == (f"ctbundle: error: {tmp_path / 'empty.tif'}: the volume is constant (every sampled "
                                   f"voxel is 0); nothing to segment")
    assert (tmp_path / "out" / "logs" / f"{table.label.iloc[1]}.log").is_file()


def test_a_worker_killed_during_a_scan_does_not_lose_the_series(three, tmp_path):
    import os
    import signal
    import threading
    import time

    from dask.distributed import Client, LocalCluster

    manifest, expected = three
    killed = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        def kill_one_busy_worker():
            deadline = time.time() + 60
            while time.time() < deadline and not killed:
                busy = [w for w, keys in client.processing().items() if keys]
                if busy:
                    time.sleep(1.0)  # into the scan's work
                    pid = client.run(os.getpid, workers=busy[:1])[busy[0]]
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                time.sleep(0.2)

        thread = threading.Thread(target=kill_one_busy_worker)
        thread.start()
        table = run_series(manifest, tmp_path / "out", client=client)
        thread.join()
    assert killed
    _same_numbers(table, expected)  # the killed scan was run again, from the start
    assert sorted(p.name for p in (tmp_path / "out" / "scans").iterdir()) == sorted(table.label)


def test_an_interrupted_series_resumes_with_the_scans_left(three, tmp_path, monkeypatch):
    """The series dies as a scan ends (each scan's fingerprint is written as it finishes), at every boundary in
    turn: after the first of three, then, rerun, after the second; each rerun analyses only the scans left, and
    the table holds every scan with the numbers of an uninterrupted run."""
    import ctbundle.series._batch as series_module

    manifest, expected = three
    real = series_module._run

    def dies_after_one(todo, out, client, workers, progress, record):
        def record_then_die(label, result):
            record(label, result)
            raise KeyboardInterrupt  # the series dies as this scan ends
        return real(todo, out, client, workers, progress, record_then_die)

    analysed = []
    for left in (3, 2):
        monkeypatch.setattr(series_module, "_run", dies_after_one)
        with pytest.raises(KeyboardInterrupt):
            run_series(manifest, tmp_path / "out", workers=1)
        analysed.append(len(list((tmp_path / "out" / "inputs").glob("*.json"))))
    monkeypatch.setattr(series_module, "_run", real)
    table = run_series(manifest, tmp_path / "out", workers=1)
    assert analysed == [1, 2] and table.seconds.notna().sum() == 1  # the last run analysed only the one left
    _same_numbers(table, expected)


def test_a_label_links_to_its_scan_whatever_it_holds(tmp_path):
    from ctbundle.series._figures import _html

    label = "n4 #2?v=<b>"
    (tmp_path / "scans" / label).mkdir(parents=True)
    (tmp_path / "scans" / label / "report.html").write_text("<html></html>")
    from ctbundle._shared.columns import SERIES_COLUMNS

    table = pd.DataFrame([{**dict.fromkeys(SERIES_COLUMNS, np.nan), "label": label, "status": "done"}])
    page = _html(table, tmp_path / "figures", tmp_path)
    assert 'href="scans/n4%20%232%3Fv%3D%3Cb%3E/report.html"' in page
    assert "<b>" not in page.split("<table", 1)[1]  # the label shown escaped, never as markup


def test_a_second_series_into_one_folder_is_refused(scans, tmp_path):
    folder, _ = scans
    out = tmp_path / "out"
    (tmp_path / "out.lock").write_text("1")  # held by a live process (pid 1), as by a series running
    with pytest.raises(ValueError, match="another ctbundle run .process 1. is writing it"):
        run_series(folder / "manifest.csv", out, workers=1)
    assert not out.exists()


def test_stale_folders_are_removed_by_exact_name_only(tmp_path):
    import os

    from ctbundle.series._batch import _remove_stale

    labels = ["a", "a.v2", "a.*", "[a]", "a b", "n04", "n04.v2"]
    scans = tmp_path / "scans"
    for label in labels:
        (scans / label).mkdir(parents=True)
        (scans / label / "summary.json").write_text("{}")
    dead = scans / "a.partial-999999999.x1y2z3"      # left by a run whose process is gone
    alive = scans / f"n04.partial-{os.getpid()}.q7"  # being written by a live run (another series)
    for folder in (dead, alive):
        folder.mkdir()
    _remove_stale(tmp_path, labels)
    assert sorted(p.name for p in scans.iterdir()) == sorted(labels + [alive.name])
    assert all((scans / label / "summary.json").is_file() for label in labels)


@pytest.mark.parametrize("text, message", [
    ("path,filaments\nx.tif,4\n", "line 1: missing column(s) theta_deg"),
    ("path,filaments,theta_deg\nmissing.tif,4,720\n", "line 2"),
    ("path,filaments,theta_deg\n{good},4,seven\n", "line 2: theta_deg 'seven'"),
    ("path,filaments,theta_deg,colour\n{good},4,720,red\n", "column 'colour'"),
    ("path,filaments,theta_deg,threshold\n{good},4,720,high\n", "line 2: argument --threshold"),
    ("path,filaments,theta_deg,label\n{good},4,720,a\n{good},4,360,a\n", "line 3: label 'a' is already used"),
    ("path,filaments,theta_deg\n{side},4,720\n", "line 2: a radiogram needs the filaments' diameter"),
    ("path,filaments,theta_deg,kind\n{good},4,720,xray\n", "line 2: kind 'xray': give ct or radiogram"),
    ("path,filaments,theta_deg,kind,diameter\n{good},4,720,radiogram,2.5\n", "line 2: "),
    ("path,filaments,theta_deg,diameter\n{good},4,720,-1\n", "line 2: --diameter -1.0: out of range"),
    ("path,filaments,theta_deg\n{good},4,nan\n", "line 2: theta_deg must be a finite angle"),
])
def test_a_bad_manifest_row_is_named_before_any_work(scans, tmp_path, text, message):
    folder, _ = scans
    manifest = tmp_path / "m.csv"
    manifest.write_text(text.format(good=folder / "n4_t720.tif", side=folder / "n4_t720.radiogram.tif"))
    with pytest.raises(ManifestError, match=None) as info:
        read_manifest(manifest)
    assert message in str(info.value) and str(manifest) in str(info.value)


def test_series_command_line(series, tmp_path, capsys):
    folder, _, out, _ = series
    assert main(["series", "--redraw", "--out", str(out)]) == 0
    page = (out / "series.html").read_text()
    assert page.count("<img") == 6 and 'href="scans/n4_t720/report.html"' in page and "theta_c" in page
    assert 'href="scans/n4_t720_side/radiogram.png"' in page
    bad = tmp_path / "bad.csv"
    bad.write_text("path,filaments\nx.tif,4\n")
    capsys.readouterr()
    assert main(["series", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing column(s) theta_deg" in err[0]
    assert not (tmp_path / "o").exists()  # nothing written for a manifest that fails its checks


def test_series_page_reads_well_in_a_browser(series, tmp_path):
    from ctbundle.report import find_browser

    if find_browser() is None:
        pytest.skip("no Chromium (Debian: apt-get install chromium)")
    from test_browser import assert_reads_well

    from ctbundle.series import draw_series

    _, _, out, _ = series
    draw_series(out)
    assert_reads_well(out / "series.html", tmp_path, min_images=6)
    assert_reads_well(out / "scans" / "n8_t720" / "report.html", tmp_path, min_images=5)
