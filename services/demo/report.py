"""``report.html`` of a demo run: one self-contained page (inline SVG charts, GIFs beside it)."""

from __future__ import annotations

import html
import json
import os
import platform
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

__all__ = ["line_chart", "write_report"]


def _esc(value: object) -> str:
    return html.escape(str(value))


def _num(value: object, digits: int = 3) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        if value.is_integer() and abs(value) < 1e15:  # a count that travelled as a float
            return str(int(value))
        return f"{value:.{digits}f}"
    return _esc(value)


def line_chart(
    xs: Sequence[float],
    series: dict[str, Sequence[float | None]],
    x_label: str,
    y_label: str,
    width: int = 560,
    height: int = 220,
) -> str:
    """An inline SVG line chart of one or more series over ``xs`` (None values are gaps)."""
    colours = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd")
    pad_l, pad_r, pad_t, pad_b = 56, 12, 12, 36
    values = [v for s in series.values() for v in s if v is not None]
    if not xs or not values:
        return "<p><em>no data</em></p>"
    x0, x1 = min(xs), max(xs)
    y0, y1 = min(values), max(values)
    if x1 == x0:
        x1 = x0 + 1.0
    if y1 == y0:
        y1 = y0 + 1.0
    w, h = width - pad_l - pad_r, height - pad_t - pad_b

    def px(x: float) -> float:
        return pad_l + (x - x0) / (x1 - x0) * w

    def py(y: float) -> float:
        return pad_t + (1.0 - (y - y0) / (y1 - y0)) * h

    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" role="img">',
        f'<rect x="{pad_l}" y="{pad_t}" width="{w}" height="{h}" fill="none" stroke="#999"/>',
    ]
    for frac in (0.0, 0.5, 1.0):
        yv, xv = y0 + frac * (y1 - y0), x0 + frac * (x1 - x0)
        parts.append(
            f'<text x="{pad_l - 4}" y="{py(yv) + 4:.1f}" font-size="10" text-anchor="end">{yv:.3g}</text>'
        )
        parts.append(
            f'<text x="{px(xv):.1f}" y="{height - pad_b + 14}" font-size="10" '
            f'text-anchor="middle">{xv:.3g}</text>'
        )
    parts.append(
        f'<text x="{pad_l + w / 2}" y="{height - 4}" font-size="11" '
        f'text-anchor="middle">{_esc(x_label)}</text>'
    )
    parts.append(
        f'<text x="12" y="{pad_t + h / 2}" font-size="11" text-anchor="middle" '
        f'transform="rotate(-90 12 {pad_t + h / 2})">{_esc(y_label)}</text>'
    )
    for k, (name, ys) in enumerate(series.items()):
        colour = colours[k % len(colours)]
        runs: list[list[str]] = [[]]
        for x, y in zip(xs, ys, strict=True):
            if y is None:
                runs.append([])
            else:
                runs[-1].append(f"{px(x):.1f},{py(y):.1f}")
        for run in runs:
            if len(run) > 1:
                parts.append(
                    f'<polyline fill="none" stroke="{colour}" stroke-width="1.5" points="{" ".join(run)}"/>'
                )
            elif run:
                x_, y_ = run[0].split(",")
                parts.append(f'<circle cx="{x_}" cy="{y_}" r="2" fill="{colour}"/>')
        parts.append(
            f'<text x="{pad_l + 8}" y="{pad_t + 14 + 13 * k}" font-size="11" '
            f'fill="{colour}">{_esc(name)}</text>'
        )
    parts.append("</svg>")
    return "".join(parts)


def _table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    head = "".join(f"<th>{_esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_num(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _gif(name: str | None, caption: str) -> str:
    if not name:
        return f"<p><em>{_esc(caption)}: not rendered (no offscreen OpenGL on this machine)</em></p>"
    img = f'<img src="{_esc(name)}" alt="{_esc(caption)}">'
    return f"<figure>{img}<figcaption>{_esc(caption)}</figcaption></figure>"


def _stage(state: dict[str, Any], name: str) -> tuple[dict[str, Any] | None, float | None]:
    rec = state.get("stages", {}).get(name)
    if rec is None:
        return None, None
    return rec["data"], rec["wall_s"]


def _missing(name: str) -> str:
    return f"<p><em>stage {name!r} has not run yet (rerun <code>dreamctl demo</code> to resume)</em></p>"


def _dataset_section(state: dict[str, Any]) -> str:
    data, _ = _stage(state, "dataset")
    if data is None:
        return _missing("dataset")
    st = data["status"]
    c = st["counts"]
    rows = [[k, c.get(k)] for k in ("sources", "clips", "windows", "frames", "rejected", "failed")]
    out = f"<p>Dataset <code>{_esc(data['id'])}</code> built by the retarget service "
    out += f"({_esc(st['status'])}).</p>"
    out += _table(["count", "value"], rows)
    if st.get("rejected"):
        rej = [
            [r["clip_id"], "; ".join(f"{x['filter']} = {x['value']}" for x in r["reasons"])]
            for r in st["rejected"]
        ]
        out += "<p>Rejected clips:</p>" + _table(["clip", "why"], rej)
    return out


def _prior_section(state: dict[str, Any]) -> str:
    data, _ = _stage(state, "prior")
    if data is None:
        return _missing("prior")
    st = data["status"]
    out = (
        f"<p>Model <code>{_esc(data['model'])}</code> trained by the prior server's training job "
        f"<code>{_esc(data['id'])}</code>: {_num(st.get('step'))} / {_num(st.get('steps'))} steps, "
        f"final loss {_num(st.get('loss'), 4)}, {_num(st.get('elapsed_s'), 0)} s.</p>"
    )
    losses = st.get("losses") or []
    if losses:
        out += line_chart([p[0] for p in losses], {"training loss": [p[1] for p in losses]}, "step", "loss")
    metrics = st.get("metrics") or {}
    if metrics:
        out += _table(["metric", "value"], [[k, v] for k, v in sorted(metrics.items())])
    return out


def _batch_section(state: dict[str, Any]) -> str:
    data, _ = _stage(state, "batch")
    if data is None:
        return _missing("batch")
    st = data["status"]
    out = (
        f"<p>Batch <code>{_esc(data['id'])}</code> from <code>{_esc(data['model'])}</code>: "
        f"{st['accepted']} accepted of {st['sampled']} sampled (budget {st['budget']}), "
        f"acceptance rate {_num(st.get('acceptance_rate'))}, {st['rounds']} rounds.</p>"
    )
    rej = st.get("rejections") or {}
    measured = st.get("measured") or {}
    names = sorted(set(rej) | set(measured))
    if names:
        rows = []
        for n in names:
            m = measured.get(n, {})
            rows.append([n, rej.get(n, 0), m.get("n"), m.get("min"), m.get("median"), m.get("max")])
        out += _table(["filter", "rejected", "judged", "min", "median", "max"], rows)
    out += _gif(data.get("reference_gif"), f"a sampled reference: {data.get('text', '')}")
    return out


def _policy_section(state: dict[str, Any]) -> str:
    data, _ = _stage(state, "policy")
    if data is None:
        return _missing("policy")
    st = data["status"]
    points = data["curve"]["points"]
    out = (
        f"<p>Trainer job <code>{_esc(data['id'])}</code>: {st['iterations']} PPO iterations, "
        f"{st['env_steps']:,} environment steps.</p>"
    )
    if points:
        steps = [p["env_steps"] / 1e6 for p in points]
        out += line_chart(
            steps, {"mean reward / step": [p["mean_reward"] for p in points]}, "env steps (M)", "reward"
        )
        out += line_chart(
            steps,
            {"success ratio": [p.get("success_ratio") for p in points]},
            "env steps (M)",
            "success ratio",
        )
    ev = data.get("evaluation")
    if ev:
        lead = ev.get("start_lead_s")
        start = "the clip's first frame" if lead is None else f"{lead:g} s before the punch"
        out += f"<p>Evaluation: {ev['episodes']} randomised environments, one episode each, "
        out += f"started at {start}.</p>"
        out += _table(
            [
                "Task",
                "Success Ratio ↑",
                "Strict (5 cm) ↑",
                "Control Error (m) ↓",
                "Terminated early",
                "Episodes",
            ],
            [
                [
                    ev["task"],
                    ev["success_ratio"],
                    ev.get("strict_success_ratio"),
                    ev.get("control_error_m"),
                    ev["terminated_ratio"],
                    ev["episodes"],
                ]
            ],
        )
    out += _gif(data.get("eval_gif"), "the policy in the training simulator (evaluation episode 0)")
    return out


def _robot_section(state: dict[str, Any]) -> str:
    data, _ = _stage(state, "robot")
    if data is None:
        return _missing("robot")
    st = data["status"]
    rows = [
        ["mode at the end", st.get("mode")],
        ["control ticks", st.get("ticks")],
        ["loop rate (Hz)", st.get("loop_hz")],
        ["jitter p99 (ms)", st.get("jitter_p99_ms")],
        ["compute p99 (ms)", st.get("compute_p99_ms")],
        ["commands sent", st.get("commands_sent")],
        ["states received", st.get("states_received")],
        ["safety events", sum((st.get("safety_counts") or {}).values())],
    ]
    out = (
        f"<p>The autonomous policy of <code>{_esc(data['policy'])}</code> loaded into a gateway over "
        f"HTTP, started with a task command and watched for {_num(data['run_s'], 1)} s on a MuJoCo sim "
        "robot over Zenoh (no reference motion at run time).</p>"
    )
    outcome, target = data.get("outcome"), data.get("target")
    if outcome and target:
        err = outcome.get("min_wrist_error_m")
        out += _table(
            ["task command and outcome (from the robot's state stream)", "value"],
            [
                [
                    "punch target (start frame, m; drawn from the task's range)",
                    ", ".join(f"{x:.3f}" for x in target),
                ],
                ["wrist-to-target distance in the goal window (m)", err],
                ["punch landed (paper: d² ≤ 0.05 m²)", "yes" if outcome.get("success") else "no"],
                ["within 5 cm", "yes" if outcome.get("success_strict") else "no"],
                ["upright the whole time", "yes" if outcome.get("upright") else "no"],
                ["largest pelvis tilt (°)", round(float(outcome.get("max_tilt_rad", 0.0)) * 57.2958, 1)],
            ],
        )
    out += _table(["gateway", "value"], rows)
    out += _gif(data.get("sim_gif"), "the policy on the sim robot, through the gateway")
    return out


_CSS = """
body { font-family: system-ui, sans-serif; max-width: 980px; margin: 2em auto; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1em; }
td, th { border: 1px solid #ccc; padding: 3px 8px; text-align: left; font-size: 14px; }
figure { display: inline-block; margin: 0.5em 1em 0.5em 0; }
figcaption { font-size: 13px; color: #555; }
code { background: #f3f3f3; padding: 0 3px; }
"""


def write_report(run_dir: Path, state: dict[str, Any]) -> Path:
    """Write ``run_dir/report.html`` (and ``report.json``); returns the HTML path."""
    walls = [[name, rec["wall_s"]] for name, rec in state.get("stages", {}).items()]
    machine = f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.platform(terse=True)}"
    body = [
        f"<h1>dreamctl demo — run {_esc(state['run_id'])}</h1>",
        f"<p>Written {datetime.now(UTC):%Y-%m-%d %H:%M} UTC on {_esc(machine)}. "
        "Every number below came from the running services' HTTP APIs.</p>",
        "<h2>Stages</h2>",
        _table(["stage", "wall (s)"], [[n, round(w, 1)] for n, w in walls]),
        "<h2>1. Robot-space dataset</h2>",
        _dataset_section(state),
        "<h2>2. Diffusion prior</h2>",
        _prior_section(state),
        "<h2>3. Reference batch and filter acceptance</h2>",
        _batch_section(state),
        "<h2>4. RL policy: training curve and evaluation</h2>",
        _policy_section(state),
        "<h2>5. On the sim robot through the gateway</h2>",
        _robot_section(state),
        "<h2>Configuration</h2>",
        f"<pre>{_esc(json.dumps(state.get('config', {}), indent=2))}</pre>",
    ]
    title = f"dreamctl demo {_esc(state['run_id'])}"
    page = f'<!doctype html><html><head><meta charset="utf-8"><title>{title}</title>'
    page += f"<style>{_CSS}</style></head><body>{''.join(body)}</body></html>\n"
    out = run_dir / "report.html"
    out.write_text(page)
    (run_dir / "report.json").write_text(json.dumps(state, indent=2, default=str) + "\n")
    return out
