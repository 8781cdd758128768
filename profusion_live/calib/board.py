"""Calibration boards: ChArUco (default) or plain checkerboard, their YAML description and printable pages.

A board is described by :class:`BoardSpec` (sizes in millimetres, as printed). ``profusion calib board``
writes three files: ``board.png`` (the page at ``dpi``), ``board.pdf`` (the same page at true size:
print it at 100 % / "actual size") and ``board.yaml`` (this description, read back by ``--board``).
Object points are in metres, board frame: x along the columns, y along the rows, z into the board.
"""
from __future__ import annotations

import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from profusion_live.errors import CalibrationError

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_BOARD",
    "PAPERS",
    "BoardSpec",
    "board_image",
    "load_board",
    "make_cv_board",
    "page_image",
    "save_board",
    "write_board",
]

#: Paper sizes (width, height) in mm, portrait.
PAPERS = {"A4": (210.0, 297.0), "A3": (297.0, 420.0), "letter": (215.9, 279.4)}


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board. ``squares_x`` x ``squares_y`` chessboard squares of ``square_mm``;
    ChArUco boards carry ``marker_mm`` ArUco markers from ``dictionary`` in the white squares."""

    kind: Literal["charuco", "checkerboard"] = "charuco"
    squares_x: int = 7
    """Squares along the board's width (columns)."""
    squares_y: int = 10
    """Squares along the board's height (rows)."""
    square_mm: float = 25.0
    marker_mm: float = 18.0
    """ArUco marker side (ChArUco only); must be smaller than ``square_mm``."""
    dictionary: str = "DICT_5X5_100"
    legacy_pattern: bool = False
    """OpenCV < 4.6 ChArUco layout (only for boards printed by old tools with an even row count)."""

    def __post_init__(self) -> None:
        if self.kind not in ("charuco", "checkerboard"):
            raise CalibrationError(f"board kind must be charuco or checkerboard, got {self.kind!r}")
        if int(self.squares_x) < 3 or int(self.squares_y) < 3:
            raise CalibrationError(f"a board needs at least 3x3 squares, got {self.squares_x}x{self.squares_y}")
        if not (self.square_mm > 0):
            raise CalibrationError(f"square size must be positive, got {self.square_mm} mm")
        if self.kind == "charuco":
            if not (0 < self.marker_mm < self.square_mm):
                raise CalibrationError(f"marker size must be in (0, square size = {self.square_mm}) mm, "
                                       f"got {self.marker_mm}")
            if not str(self.dictionary).startswith("DICT_"):
                raise CalibrationError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_100)")

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the checkered area in mm."""
        return self.squares_x * self.square_mm, self.squares_y * self.square_mm

    @property
    def inner_corners(self) -> tuple[int, int]:
        """Inner chessboard corners (columns, rows): the points a detection can find."""
        return self.squares_x - 1, self.squares_y - 1

    def object_points(self) -> np.ndarray:
        """All inner corners in the board frame (metres) [N, 3], row-major (id = row * (squares_x - 1) + col)."""
        nx, ny = self.inner_corners
        s = self.square_mm / 1000.0
        j, i = np.mgrid[0:ny, 0:nx]
        return np.stack([(i.ravel() + 1) * s, (j.ravel() + 1) * s, np.zeros(nx * ny)], axis=1)

    def describe(self) -> str:
        if self.kind == "charuco":
            return (f"ChArUco {self.squares_x}x{self.squares_y} squares of {self.square_mm:g} mm, "
                    f"{self.marker_mm:g} mm {self.dictionary} markers")
        return f"checkerboard {self.squares_x}x{self.squares_y} squares of {self.square_mm:g} mm"


DEFAULT_BOARD = BoardSpec()


def _dictionary_id(name: str) -> int:
    import cv2

    v = getattr(cv2.aruco, str(name), None)
    if not isinstance(v, int):
        raise CalibrationError(f"unknown ArUco dictionary {name!r} (e.g. DICT_5X5_100, DICT_4X4_50, DICT_6X6_250)")
    return v


def make_cv_board(spec: BoardSpec) -> Any:
    """The OpenCV ``cv2.aruco.CharucoBoard`` of a ChArUco spec (None for a checkerboard)."""
    import cv2

    if spec.kind != "charuco":
        return None
    d = cv2.aruco.getPredefinedDictionary(_dictionary_id(spec.dictionary))
    b = cv2.aruco.CharucoBoard((int(spec.squares_x), int(spec.squares_y)), spec.square_mm / 1000.0,
                               spec.marker_mm / 1000.0, d)
    if spec.legacy_pattern:
        b.setLegacyPattern(True)
    n_markers = (spec.squares_x * spec.squares_y) // 2
    if n_markers > int(d.bytesList.shape[0]):
        raise CalibrationError(f"{spec.dictionary} has {d.bytesList.shape[0]} markers; a "
                               f"{spec.squares_x}x{spec.squares_y} ChArUco board needs {n_markers}")
    return b


def save_board(path: str | os.PathLike[str], spec: BoardSpec, *, paper: str | None = None) -> Path:
    """Write the board description YAML."""
    from profusion_live.util import atomic_write

    d: dict[str, Any] = {"board": asdict(spec)}
    if paper:
        d["paper"] = paper
    path = Path(path)
    atomic_write(path, "# profusion_live calibration board (sizes in mm as printed)\n"
                 + yaml.safe_dump(d, sort_keys=False))
    return path


def load_board(path: str | os.PathLike[str]) -> BoardSpec:
    """Read a board description YAML written by :func:`save_board` (CalibrationError when invalid)."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise CalibrationError(f"cannot read board description {p}: {e}") from e
    except yaml.YAMLError as e:
        raise CalibrationError(f"board description {p} is not valid YAML: {e}") from e
    if isinstance(data, dict) and isinstance(data.get("board"), dict):
        data = data["board"]
    if not isinstance(data, dict):
        raise CalibrationError(f"board description {p} must be a mapping with a 'board' section")
    known = set(BoardSpec.__dataclass_fields__)
    unknown = set(data) - known
    if unknown:
        raise CalibrationError(f"board description {p}: unknown keys {sorted(unknown)} (known: {sorted(known)})")
    try:
        kw: dict[str, Any] = {k: (int(v) if k in ("squares_x", "squares_y") else v) for k, v in data.items()}
        return BoardSpec(**kw)
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"board description {p}: {e}") from e


def board_image(spec: BoardSpec, px_per_mm: float, *, margin_mm: float = 0.0) -> np.ndarray:
    """The board (uint8, white = 255) at ``px_per_mm``, with a white ``margin_mm`` around the squares."""
    import cv2

    w_mm, h_mm = spec.size_mm
    w, h = round(w_mm * px_per_mm), round(h_mm * px_per_mm)
    if spec.kind == "charuco":
        img = make_cv_board(spec).generateImage((w, h), marginSize=0, borderBits=1)
    else:
        img = np.full((h, w), 255, np.uint8)
        xs = np.round(np.arange(spec.squares_x + 1) * spec.square_mm * px_per_mm).astype(int)
        ys = np.round(np.arange(spec.squares_y + 1) * spec.square_mm * px_per_mm).astype(int)
        for r in range(spec.squares_y):
            for c in range(spec.squares_x):
                if (r + c) % 2 == 0:
                    img[ys[r]:ys[r + 1], xs[c]:xs[c + 1]] = 0
    m = round(margin_mm * px_per_mm)
    if m > 0:
        img = cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=255)
    return img


def page_image(spec: BoardSpec, *, paper: str = "A4", dpi: float = 300.0) -> np.ndarray:
    """A printable page (uint8) with the board centred and a caption giving its sizes in mm."""
    import cv2

    if paper not in PAPERS:
        raise CalibrationError(f"unknown paper {paper!r}; use one of {', '.join(PAPERS)}")
    pw_mm, ph_mm = PAPERS[paper]
    bw_mm, bh_mm = spec.size_mm
    if bw_mm > pw_mm and bh_mm <= pw_mm and bw_mm <= ph_mm:  # landscape board on a portrait page: rotate later
        pw_mm, ph_mm = ph_mm, pw_mm
    if bw_mm > pw_mm - 10 or bh_mm > ph_mm - 20:
        raise CalibrationError(f"{spec.describe()} ({bw_mm:g} x {bh_mm:g} mm) does not fit on {paper} with margins; "
                               "use fewer or smaller squares, or --paper A3")
    ppm = dpi / 25.4
    W, H = round(pw_mm * ppm), round(ph_mm * ppm)
    page = np.full((H, W), 255, np.uint8)
    b = board_image(spec, ppm)
    y0, x0 = (H - b.shape[0]) // 2, (W - b.shape[1]) // 2
    page[y0:y0 + b.shape[0], x0:x0 + b.shape[1]] = b
    text = f"{spec.describe()} - board {bw_mm:g} x {bh_mm:g} mm - print at 100% and check one square = {spec.square_mm:g} mm"
    scale = max(0.3, 0.6 * dpi / 300.0)
    thick = max(1, round(dpi / 300.0))
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    if tw > W - 20:
        scale *= (W - 20) / tw
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    ty = min(H - th, y0 + b.shape[0] + round(6 * ppm))
    cv2.putText(page, text, ((W - tw) // 2, ty), cv2.FONT_HERSHEY_SIMPLEX, scale, 0, thick, cv2.LINE_AA)
    # a 50 mm scale bar to check the print
    bar = round(50 * ppm)
    yb = max(th + 4, y0 - round(8 * ppm))
    cv2.rectangle(page, (x0, yb), (x0 + bar, yb + max(2, round(ppm))), 0, -1)
    cv2.putText(page, "50 mm", (x0 + bar + int(2 * ppm), yb + round(ppm)), cv2.FONT_HERSHEY_SIMPLEX,
                scale, 0, thick, cv2.LINE_AA)
    return page


def write_board(out_dir: str | os.PathLike[str], spec: BoardSpec = DEFAULT_BOARD, *, paper: str = "A4",
                dpi: float = 300.0, stem: str = "board") -> dict[str, Path]:
    """Write ``<stem>.png``, ``<stem>.pdf`` (true size) and ``<stem>.yaml`` into ``out_dir``; returns the paths."""
    import cv2
    from PIL import Image

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    page = page_image(spec, paper=paper, dpi=dpi)
    paths = {"png": out / f"{stem}.png", "pdf": out / f"{stem}.pdf", "yaml": out / f"{stem}.yaml"}
    ok, buf = cv2.imencode(".png", page)
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 PNG
        raise CalibrationError("cannot encode the board PNG")
    from profusion_live.util import atomic_write

    atomic_write(paths["png"], buf.tobytes())
    # Bilevel image: the PDF page is exactly width/dpi x height/dpi inches, so it prints at true size.
    tmp = paths["pdf"].with_name(f".{stem}.pdf.tmp")
    Image.fromarray(page).convert("1", dither=Image.Dither.NONE).save(tmp, "PDF", resolution=float(dpi))
    os.replace(tmp, paths["pdf"])
    save_board(paths["yaml"], spec, paper=paper)
    log.info("board: %s on %s at %g dpi -> %s", spec.describe(), paper, dpi, out)
    return paths
