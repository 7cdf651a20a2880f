"""The DreamWAM paper's reported numbers (docs/protocol.md), printed beside measured rows."""

from __future__ import annotations

from bench.core.vocab import SUITE_COLUMNS
from bench.reporting.aggregate import LIBERO_COLS, PARTIAL, PLUS_COLS, PLUS_NAMES, SUBSET, UNEVEN
from bench.reporting.markdown import avg_md, cell_md

# Two seeds each; per-column values, then the paper's Avg.
PAPER_PLUS = {
    "Fast-WAM": ([16.26, 44.13, 66.82, 79.77, 52.60, 38.54, 61.38], 51.36),
    "DreamWAM-uncond": ([30.39, 59.23, 77.29, 85.90, 64.68, 56.65, 69.97], 63.44),
    "Fast-WAM-Joint": ([39.59, 60.90, 92.32, 94.57, 57.62, 58.59, 80.52], 69.16),
    "DreamWAM": ([53.78, 63.61, 94.80, 96.67, 71.56, 67.15, 80.72], 75.47),
}
PAPER_LIBERO = {
    "Fast-WAM": ([97.0, 99.8, 97.6, 94.8], 97.30),
    "DreamWAM-uncond": ([99.2, 99.6, 98.4, 96.4], 98.40),
    "Fast-WAM-Joint": ([99.4, 98.2, 98.8, 95.6], 98.00),
    "DreamWAM": ([99.6, 99.8, 98.6, 97.6], 98.90),
}
POLICY_NAMES = {"fastwam": "Fast-WAM", "fastwam_joint": "Fast-WAM-Joint", "dreamwam": "DreamWAM",
                "dreamwam_uncond": "DreamWAM-uncond"}

#: after the tables, where a LIBERO-Plus row was prompted otherwise than the paper's runs
CLEAN_PROMPTS_NOTE = (
    "\u00b6 prompted with each variant's clean instruction (`--prompt-source clean`, the "
    "default); upstream's LIBERO-Plus loop prompts with `task.language`, whose variant tag "
    "leaks into the prompt, so these rows are not the paper's condition: rerun with "
    "`--prompt-source official` to compare like with like.\n")
#: under every reference table: what the rows and marks are
REFERENCE_NOTE = (
    "Reference rows are the paper's reported numbers, not measured "
    f"here. * Avg. over the columns present only; {PARTIAL} from a run "
    f"that has not finished or has error rows; {UNEVEN} seeds over "
    f"different episodes; {SUBSET} fewer episodes per seed than the "
    "protocol's, which the paper's rows ran in full: not comparable. "
    "Policy names map: " + ", ".join(f"{k} = {v}" for k, v in POLICY_NAMES.items()) + ".\n")


def _prompts(rows) -> dict[str, set]:
    """The LIBERO-Plus prompt source(s) behind each measured label (a row without a manifest
    says nothing)."""
    out: dict[str, set] = {}
    for r in rows:
        run = r.get("_run")
        if r.get("suite") == "libero_plus" and run is not None and run.manifest is not None:
            extra = run.config.get("extra") or {}
            out.setdefault(r.get("_label") or r["policy"], set()).add(
                extra.get("prompt_source", "clean"))
    return out


def _rows(title, cols, names, measured, paper, digits, prompts=None):
    head = ["Policy", "source"] + [names[c] for c in cols] + ["Avg."]
    out = [f"### {title}: measured vs the DreamWAM paper (reference, two seeds)",
           "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for pol in (measured.policies() if measured else []):
        src = "measured"
        if prompts and prompts.get(pol, set()) - {"official"}:
            src = "measured, clean prompts \u00b6"  # not the paper's condition: see the note
        out.append("| " + " | ".join([pol, src] + [cell_md(measured, pol, c) for c in cols]
                                     + [avg_md(measured, pol)]) + " |")
        if measured.substitutes[pol]:
            out.append("| " + " | ".join(
                [pol, "substitute share"] + [f"{100 * measured.substitutes[pol][c] / n:.0f}%"
                                             if (n := measured.episodes(pol, c)) else "-"
                                             for c in cols] + [""]) + " |")
    for name, (vals, avg) in paper.items():
        out.append("| " + " | ".join([f"*{name}*", "*paper (reference)*"]
                                     + [f"*{v:.{digits}f}*" for v in vals]
                                     + [f"*{avg:.{digits}f}*"]) + " |")
    return "\n".join(out) + "\n"


def reference_md(tables, rows=()) -> str:
    by = {t.title: t for t in tables}
    prompts = _prompts(rows)
    parts = [_rows("LIBERO-Plus", PLUS_COLS, PLUS_NAMES, by.get("LIBERO-Plus"), PAPER_PLUS, 2,
                   prompts),
             _rows("LIBERO", LIBERO_COLS, SUITE_COLUMNS, by.get("LIBERO"), PAPER_LIBERO, 2)]
    clean = any(v - {"official"} for v in prompts.values())
    return "\n".join(parts) + (CLEAN_PROMPTS_NOTE if clean else "") + REFERENCE_NOTE

