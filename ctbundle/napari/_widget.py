"""ctbundle in napari (npe2 manifest ``ctbundle/napari/napari.yaml``; ``pip install "ctbundle[napari]"``).

- A reader for a results folder of ``ctbundle track`` or ``ctbundle analyze``: the layers of
  :func:`ctbundle.napari.results_layers` (the volume, labels, sections, tracks, flagged slices).
- A reader for every volume ctbundle reads (TIFF, a folder of TIFF slices, npy, Zarr) to scale, lazily.
- A dock widget that runs ``track`` or ``analyze`` on an open volume in a worker thread (the viewer stays
  live, a busy bar runs) and adds the result layers when done.
"""

from __future__ import annotations

from pathlib import Path

from ._layers import is_results_folder, results_layers, volume_layer

__all__ = ["get_results_reader", "get_volume_reader", "TrackWidget", "open_viewer"]


def get_results_reader(path):
    """napari reader hook: a reader for a ctbundle results folder, else None."""
    if isinstance(path, list):
        path = path[0] if len(path) == 1 else None
    if path is None or not is_results_folder(path):
        return None
    return lambda p: results_layers(p[0] if isinstance(p, list) else p)


def get_volume_reader(path):
    """napari reader hook: a reader for a volume ctbundle can read with its voxel size, else None (napari
    then offers the file to its other readers)."""
    from ..io import read_volume

    if isinstance(path, list):
        path = path[0] if len(path) == 1 else None
    if path is None or is_results_folder(path):
        return None
    try:
        vol = read_volume(path)
    except (ValueError, OSError):
        return None
    return lambda _: [volume_layer(vol)]


def open_viewer(folder, volume=None, *, color_by: str | None = None, show: bool = True, layers=None):
    """A napari viewer with the layers of a results folder (``ctbundle view``); ``color_by`` a column
    of tracks.csv for the tracks' colours; ``layers`` the folder's layers if already built."""
    import napari

    viewer = napari.Viewer(title=f"ctbundle: {Path(folder).name}", show=show)
    if layers is None:
        layers = results_layers(folder, volume=volume, color_by=color_by)
    for data, kwargs, kind in layers:
        getattr(viewer, f"add_{kind}")(data, **kwargs)
    return viewer


def _qt_widget_base():
    from qtpy.QtWidgets import QWidget

    return QWidget


class TrackWidget(_qt_widget_base()):
    """Run ``ctbundle track`` or ``analyze`` on an open volume (its file) into a folder, in a worker
    thread, and add the result layers."""

    def __init__(self, napari_viewer):
        from qtpy.QtWidgets import (QCheckBox, QComboBox, QDoubleSpinBox, QFormLayout, QLabel, QLineEdit,
                                    QProgressBar, QPushButton, QSpinBox)

        super().__init__()
        self.viewer = napari_viewer
        form = QFormLayout(self)
        self.layer = QComboBox()
        self.filaments = QSpinBox()
        self.filaments.setRange(0, 10000)
        self.filaments.setSpecialValueText("infer")
        self.diameter = QDoubleSpinBox()
        self.diameter.setRange(0.0, 1000.0)
        self.diameter.setDecimals(3)
        self.diameter.setSpecialValueText("learn")
        self.analyze = QCheckBox("measure the bundle (analyze)")
        self.analyze.setChecked(True)
        self.labels = QCheckBox("write labels")
        self.out = QLineEdit()
        self.out.setPlaceholderText("output folder (default: beside the volume)")
        self.run_button = QPushButton("Run")
        self.progress = QProgressBar()
        self.progress.setRange(0, 1)
        self.status = QLabel("")
        self.status.setWordWrap(True)
        for label, widget in (("volume", self.layer), ("filaments", self.filaments), ("diameter (mm)", self.diameter),
                              ("", self.analyze), ("", self.labels), ("output", self.out), ("", self.run_button),
                              ("", self.progress), ("", self.status)):
            form.addRow(label, widget)
        self.run_button.clicked.connect(self.run)
        napari_viewer.layers.events.inserted.connect(self._refresh)
        napari_viewer.layers.events.removed.connect(self._refresh)
        self._refresh()

    def _refresh(self, *_):
        self.layer.clear()
        self.layer.addItems([layer.name for layer in self.viewer.layers if layer.__class__.__name__ == "Image"])

    def argv(self) -> list[str]:
        """The command line this run stands for (also what it runs)."""
        name = self.layer.currentText()
        if not name:
            raise ValueError("open a volume first")
        layer = self.viewer.layers[name]
        path = layer.metadata.get("path") or getattr(layer.source, "path", None)
        if not path:
            raise ValueError(f"layer {name!r} has no file: open the volume from disk to track it")
        out = self.out.text().strip() or str(Path(path).with_suffix("")) + "_ctbundle"
        argv = ["analyze" if self.analyze.isChecked() else "track", str(path), "--out", out,
                "--voxel-size", ",".join(f"{v:g}" for v in layer.scale)]
        if self.filaments.value():
            argv += ["--filaments", str(self.filaments.value())]
        if self.diameter.value():
            argv += ["--diameter", f"{self.diameter.value():g}"]
        if self.labels.isChecked():
            argv.append("--labels")
        if argv[0] == "analyze":
            argv.append("--no-render")
        return argv

    def run(self):
        from napari.qt.threading import thread_worker

        try:
            argv = self.argv()
        except ValueError as exc:
            self.status.setText(str(exc))
            return
        out = argv[argv.index("--out") + 1]

        @thread_worker
        def work():
            from ..pipeline import run_argv

            failed: list[str] = []

            def say(text: str, error: bool = False) -> None:
                if error:
                    failed.append(text)

            rc = run_argv(argv[0], argv[1:] + (["--force"] if Path(out).exists() else []), say)
            return rc, failed

        def done(result):
            rc, lines = result
            self.progress.setRange(0, 1)
            self.run_button.setEnabled(True)
            if rc in (0, 1) and is_results_folder(out):
                for data, kwargs, kind in results_layers(out):
                    if kind != "image":  # the volume is open already
                        getattr(self.viewer, f"add_{kind}")(data, **kwargs)
            self.status.setText(f"{'done' if rc == 0 else 'failed'}: {out}" + (f"\n{lines[-1]}" if lines else ""))

        self.progress.setRange(0, 0)  # busy
        self.run_button.setEnabled(False)
        self.status.setText("ctbundle " + " ".join(argv))
        worker = work()
        worker.returned.connect(done)
        worker.start()
        self._worker = worker
