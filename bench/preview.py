"""``bench preview``: a contact sheet of what a policy sees under each perturbation level.

Rows are perturbations (the seven dimensions, or the ``--perturb`` specs given), columns the
clean scene then levels 1-5; each cell is the upright agentview image after the wait steps (so a
``robot`` perturbation in ``liberoplus`` mode shows the arm's drift, as the policy would see it),
captioned with the realised parameters (for ``language``, the instruction).
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from bench.core.errors import BenchError

DEFAULT_ROWS = (("camera", {}), ("robot", {}), ("language", {}), ("light", {}), ("background", {}),
                ("noise", {"kind": "motion_blur"}), ("layout", {}))
SKIP = {"level", "seed", "off_start", "qpos", "per_surface", "axis_azimuth"}
ABBREV = {"azimuth": "az", "elevation": "el", "distance_scale": "dist", "specular": "spec",
          "diffuse": "diff", "ambient": "amb", "shadows": "shad", "severity": "sev",
          "mean_shift": "shift", "rotate": "rot", "legacy_sizes": "legacy", "surfaces": "on"}


def caption(name: str, realised: dict, instruction: str) -> str:
    if name == "language":
        return instruction
    parts = []
    for k, v in realised.items():
        if k in SKIP or v is None or v is False:
            continue
        if isinstance(v, float):
            v = f"{v:.3g}"
        elif isinstance(v, list):
            v = "/".join(f"{x:.4g}" if isinstance(x, float) else str(x) for x in v)
        elif isinstance(v, dict):
            v = "/".join(f"{x:.2g}" for x in v.get("link_rgb", []))
        parts.append(f"{ABBREV.get(k, k)}={v}")
    if "per_surface" in realised:
        for s, spec in realised["per_surface"].items():
            if isinstance(spec, dict):
                spec = spec["pattern"]
            elif isinstance(spec, list):
                spec = "/".join(f"{x:.2g}" for x in spec)
            parts.append(f"{s}:{spec}")
    return " ".join(parts)


def _text_band(lines: list[str], width: int, height: int, scale: float) -> np.ndarray:
    import cv2

    band = np.full((height, width, 3), 255, np.uint8)
    step = int(round(22 * scale)) + 2
    for i, line in enumerate(lines):
        y = step * (i + 1) - 2
        if y > height:
            break
        cv2.putText(band, line, (3, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return band


def _wrap(text: str, width: int, scale: float) -> list[str]:
    """Greedy word wrap by the rendered width of cv2's Hershey font."""
    import cv2

    lines, cur = [], ""
    for word in text.split():
        trial = f"{cur} {word}".strip()
        if cv2.getTextSize(trial, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] <= width - 6 or not cur:
            cur = trial
        else:
            lines.append(cur)
            cur = word
    return lines + [cur] if cur else lines


def _cell(img: np.ndarray, text: str, cell: int, lines: int) -> np.ndarray:
    import cv2

    if img.shape[0] != cell:
        img = cv2.resize(img, (cell, cell), interpolation=cv2.INTER_AREA)
    scale = 0.27 * cell / 128
    wrapped = _wrap(text, cell, scale)[:lines] or [""]
    band = _text_band(wrapped, cell, int(lines * (22 * scale + 2)) + 4, scale)
    return np.concatenate([img, band], axis=0)


def render_sheet(suite: str, task: int, rows=None, cell: int = 128, seed: int = 0,
                 init_state: int = 0, wait_steps: int = 10, levels=(1, 2, 3, 4, 5),
                 lines: int = 5, progress=None) -> np.ndarray:
    """The contact sheet as an RGB uint8 array. ``rows``: [(name, params), ...]."""
    from bench.sim.env import LiberoEnv
    from bench.core.vocab import NOOP_ACTION
    from bench.sim.libero import load_init_states, suite_tasks
    from perturbations import PERTURBATIONS

    tasks = suite_tasks(suite)
    if not 0 <= task < len(tasks):
        raise BenchError(f"--task {task} out of range for {suite} (0..{len(tasks) - 1})")
    t = tasks[task]
    rows = list(rows or DEFAULT_ROWS)
    init = load_init_states(t.init_states_file)
    if not 0 <= init_state < len(init):
        raise BenchError(f"--init-state {init_state} out of range for {suite} task {task} "
                         f"(0..{len(init) - 1})")
    env = LiberoEnv(t.bddl_file, image_size=cell, cameras=("agentview",))
    try:
        def shot(perts):
            # a perturbation that adds objects builds its own scene, as a run's worker does
            scene = t.bddl_file
            for p, realised in perts:
                if p.rebuilds_scene:
                    scene = p.scene(scene, realised) or scene
            e = env if scene == t.bddl_file else LiberoEnv(scene, image_size=cell,
                                                            cameras=("agentview",))
            try:
                # fixtures where a run with this seed and init state puts them
                _, info = e.reset(seed=seed, options={
                    "init_state": init[init_state], "perturbations": perts,
                    "instruction": t.language,
                    "fixture_seed": [seed, zlib.crc32(suite.encode()), task, init_state]})
                for i in range(wait_steps):
                    e.step(NOOP_ACTION, render=i == wait_steps - 1)
                return e.images()["agentview"], info["instruction"]
            finally:
                if e is not env:
                    e.close()

        clean, text = shot([])
        sheet_rows = []
        for name, params in rows:
            cls = PERTURBATIONS.get(name)
            cells = [_cell(clean, f"clean: {text}" if name == "language" else "clean", cell, lines)]
            for lv in levels:
                try:
                    p = cls(**{**params, "level": lv})
                except BenchError:
                    p = cls(**params) if lv == levels[0] else None
                if p is None:
                    cells.append(np.full_like(cells[0], 255))
                    continue
                # one generator per row, not per level: the levels of a row share their draws
                # (directions, textures, signs), so the sheet shows the magnitude growing
                rng = np.random.default_rng(np.random.SeedSequence(
                    [seed, zlib.crc32(name.encode())]))
                realised = p.sample(rng)
                img, instr = shot([(p, realised)])
                cells.append(_cell(img, caption(name, realised, instr), cell, lines))
                if progress:
                    progress(f"{name} level {lv}")
            label = _text_band([name], cells[0].shape[0], 20, 0.45)
            label = np.rot90(label).copy()
            sheet_rows.append(np.concatenate([label] + cells, axis=1))
        header = _header(sheet_rows[0].shape[1], cell, levels, f"{suite} task {task}: {t.language}")
        return np.concatenate([header] + sheet_rows, axis=0)
    finally:
        env.close()


def _header(width: int, cell: int, levels, title: str) -> np.ndarray:
    import cv2

    band = np.full((36, width, 3), 255, np.uint8)
    cv2.putText(band, title[: width // 7], (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                cv2.LINE_AA)
    for i, name in enumerate(["clean"] + [f"level {lv}" for lv in levels]):
        cv2.putText(band, name, (20 + i * cell + 4, 31), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 120), 1, cv2.LINE_AA)
    return band


def cmd_preview(a) -> int:
    import sys

    import cv2

    from perturbations import parse_perturb
    from bench.sim.render import setup_gl
    from bench.core.vocab import canonical_suite

    out = Path(a.out)  # checked before minutes of rendering, not after
    if out.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise BenchError(f"-o {a.out}: give a .png or .jpg file name")
    if out.is_dir():
        raise BenchError(f"-o {a.out} is a folder; give a .png or .jpg file name in it")
    if out.parent.exists() and not out.parent.is_dir():
        raise BenchError(f"-o {a.out}: {out.parent} is a file, not a folder; give a path in a "
                         "folder")
    if not out.parent.is_dir():
        raise BenchError(f"-o {a.out}: the folder {out.parent} does not exist; create it first")
    if not 16 <= a.cell <= 1024:  # the range bench run's --image-size takes
        raise BenchError(f"--cell must be in 16..1024, got {a.cell}")
    if a.wait_steps < 0:
        raise BenchError(f"--wait-steps must be >= 0, got {a.wait_steps}")
    if not 0 <= a.seed < 2 ** 32:  # what numpy's and MuJoCo's seeding take
        raise BenchError(f"--seed must be in 0..{2 ** 32 - 1}, got {a.seed}")
    from bench.core.vocab import LIBERO_SUITES

    if canonical_suite(a.suite) not in LIBERO_SUITES + ("libero_plus", "libero_plus_sweep"):
        raise BenchError(f"--suite {a.suite!r} is not a LIBERO suite; choose from "
                         f"{', '.join(LIBERO_SUITES)}")
    if canonical_suite(a.suite).startswith("libero_plus"):
        raise BenchError(f"preview shows a LIBERO suite's scene under --perturb levels; "
                         f"{a.suite} is a list of variants: pass the LIBERO suite it perturbs "
                         "(libero_spatial, ...) with --perturb")
    rows = [parse_perturb(p) for p in a.perturb] or None
    setup_gl()
    from bench.core.errors import EpisodeError

    try:
        sheet = render_sheet(canonical_suite(a.suite), a.task, rows, cell=a.cell, seed=a.seed,
                             init_state=a.init_state, wait_steps=a.wait_steps,
                             progress=None if a.quiet else lambda s: print(s, file=sys.stderr))
    except EpisodeError as e:  # a scene that cannot be built or reset with these perturbations
        raise BenchError(f"preview: {e}; try other --perturb parameters") from None
    if not cv2.imwrite(a.out, sheet[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise BenchError(f"could not write {a.out!r} (is the folder writable?)")
    print(f"wrote {a.out} ({sheet.shape[1]}x{sheet.shape[0]})", file=sys.stderr)
    return 0


def register_cli(subparsers, commands: dict) -> None:
    """Add ``bench preview`` to the CLI's subparsers and its handler to ``commands``."""
    p = subparsers.add_parser("preview", help="contact sheet of perturbation levels on a scene")
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--perturb", action="append", default=[], metavar="NAME:K=V,...",
                   help="rows to show (default: all seven dimensions); level is set per column")
    p.add_argument("-o", "--out", default="preview.png")
    p.add_argument("--cell", type=int, default=128, help="cell size in pixels")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--init-state", type=int, default=0)
    p.add_argument("--wait-steps", type=int, default=10, help="no-op steps before the shot")
    p.add_argument("--quiet", action="store_true")
    commands["preview"] = cmd_preview
