"""``drarl case plot --labels`` and ``drarl gallery``: ground-truth reason objects are drawn in
highlight-coloured, the gallery is one panel per labelled case, bad folders and labels exit 2.

Three short recordings (4 s after a 5 s warm-up) are made once in a fresh libsumo process
(:func:`sumo_isolation.run_isolated`); every plot runs through :func:`drarl_sumo.cli.main`.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest
from sumo_isolation import run_isolated

from drarl_sumo.cases import Case
from drarl_sumo.cli import main
from drarl_sumo.mcap_io import write_case
from drarl_sumo.scenarios.labels import LABELS_FILE, CaseLabel, ReasonObject, write_labels
from drarl_sumo.sim.record import RecordConfig, record_random_traffic
from drarl_sumo.viz import GALLERY_DPI, GALLERY_PANEL_IN

PANEL_PX = round(GALLERY_PANEL_IN * GALLERY_DPI)
HIGHLIGHT = np.array([192, 0, 192]) / 255.0  # viz.HIGHLIGHT_COLOUR: highlighted reason objects

#: (net, seed, family); the casual case has no reason object.
RUNS = (
    ("intersection", 1, "pedestrian_rush"),
    ("two_lane_road", 2, "casual"),
    ("intersection", 3, "pedestrian_rush"),
)


def record_short_cases(runs: list[tuple[str, int]]) -> list[Case]:
    """Record ``(net, seed)`` runs of 4 s after a 5 s warm-up, one after the other."""
    return [
        record_random_traffic(RecordConfig(net=net, seed=seed, seconds=4.0, warmup_s=5.0))
        for net, seed in runs
    ]


def _reason_of(case: Case) -> ReasonObject:
    """The object tracked longest in the case, with its onset at the middle of its track."""
    valid = case.objects.valid
    i = int(np.argmax(valid.sum(axis=1)))
    frames = np.flatnonzero(valid[i])
    return ReasonObject(id=case.objects.ids[i], onset_time=float(case.t[frames[len(frames) // 2]]))


@pytest.fixture(scope="module")
def case_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with ``cases/*.mcap`` and a ``labels.jsonl`` labelling all of them."""
    root = tmp_path_factory.mktemp("labelled")
    cases = run_isolated(record_short_cases, [(net, seed) for net, seed, _ in RUNS])
    (root / "cases").mkdir()
    labels = []
    for case, (_, _, family) in zip(cases, RUNS, strict=True):
        rel = f"cases/{case.case_id}.mcap"
        write_case(case, root / rel)
        reasons = () if family == "casual" else (_reason_of(case),)
        labels.append(CaseLabel(case.case_id, family, rel, reasons))
    write_labels(root / LABELS_FILE, labels)
    return root


def _labelled(case_dir: Path, family: str) -> Path:
    """The file of the first case of ``family``."""
    _, seed, _ = next(r for r in RUNS if r[2] == family)
    return next((case_dir / "cases").glob(f"*-s{seed}.mcap"))


def _image(path: Path) -> np.ndarray:
    """``(H, W, 3)`` RGB floats in [0, 1]."""
    return plt.imread(path)[..., :3]


def _highlight_pixels(img: np.ndarray) -> int:
    return int((np.abs(img - HIGHLIGHT).max(axis=-1) < 0.06).sum())


def _err_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, lines
    assert "Traceback" not in err
    return lines[0]


def test_plot_with_labels_draws_the_reason_object_highlighted(case_dir: Path, tmp_path: Path) -> None:
    case_file = _labelled(case_dir, "pedestrian_rush")
    plain, hot = tmp_path / "plain.png", tmp_path / "hot.png"
    assert main(["case", "plot", str(case_file), "-o", str(plain)]) == 0
    assert (
        main(["case", "plot", str(case_file), "-o", str(hot), "--labels", str(case_dir / LABELS_FILE)]) == 0
    )
    a, b = _image(plain), _image(hot)
    assert a.shape == b.shape
    assert not np.array_equal(a, b)
    assert _highlight_pixels(a) == 0
    assert _highlight_pixels(b) > 200  # the track, the onset ring and its annotation


def test_plot_with_an_empty_reason_list_highlights_nothing(case_dir: Path, tmp_path: Path) -> None:
    case_file = _labelled(case_dir, "casual")
    plain, labelled = tmp_path / "plain.png", tmp_path / "casual.png"
    assert main(["case", "plot", str(case_file), "-o", str(plain)]) == 0
    assert (
        main(["case", "plot", str(case_file), "-o", str(labelled), "--labels", str(case_dir / LABELS_FILE)])
        == 0
    )
    a, b = _image(plain), _image(labelled)
    assert _highlight_pixels(b) == 0
    assert not np.array_equal(a, b)  # the title names the family and "no reason objects"


def test_plot_of_a_case_missing_from_the_labels_exits_2(
    case_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    case_file = _labelled(case_dir, "casual")
    other = tmp_path / LABELS_FILE
    write_labels(other, [CaseLabel("someone-else", "casual", "x.mcap")])
    out = tmp_path / "x.png"
    assert main(["case", "plot", str(case_file), "-o", str(out), "--labels", str(other)]) == 2
    line = _err_line(capsys)
    assert "no label" in line
    assert repr(case_file.stem) in line  # names the case (files are named by case id)
    assert not out.exists()


@pytest.mark.parametrize(
    ("extra", "panels", "shape"),
    [
        ([], 3, (1, 3)),  # fewer cases than the default 4 columns: one row of 3
        (["--cols", "2"], 3, (2, 2)),
        (["--cols", "1", "--max", "2"], 2, (2, 1)),
        (["--family", "pedestrian_rush"], 2, (1, 2)),
        (["--family", "casual"], 1, (1, 1)),
    ],
)
def test_gallery_grows_with_panels_and_columns(
    case_dir: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    extra: list[str],
    panels: int,
    shape: tuple[int, int],
) -> None:
    out = tmp_path / "gallery.png"
    assert main(["gallery", str(case_dir), "-o", str(out), *extra]) == 0
    assert f"{panels} of" in capsys.readouterr().out
    img = _image(out)
    rows, cols = shape
    assert img.shape[:2] == (rows * PANEL_PX, cols * PANEL_PX)
    # only reason-object cases put highlight-coloured in the picture
    assert (_highlight_pixels(img) > 0) == ("casual" not in extra)


def test_gallery_of_an_unknown_family_exits_2(
    case_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "g.png"
    assert main(["gallery", str(case_dir), "-o", str(out), "--family", "alien_landing"]) == 2
    line = _err_line(capsys)
    assert "alien_landing" in line
    assert "casual" in line  # lists the families there are
    assert not out.exists()


def test_gallery_without_labels_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "g.png"
    assert main(["gallery", str(tmp_path), "-o", str(out)]) == 2
    assert LABELS_FILE in _err_line(capsys)
    assert main(["gallery", str(tmp_path / "nowhere"), "-o", str(out)]) == 2
    assert "not a folder" in _err_line(capsys)
    assert not out.exists()
