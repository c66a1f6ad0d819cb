"""How the bedside program shows recommendations: a live rich table, or one plain line per reading."""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass

from rich.console import Group, RenderableType
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from clients.bedside.types import Alarm, IngestResult, Recommendation, Session

MAX_ALARM_LINES = 8  # the live panel keeps the newest few; `alarms` lists them all


@dataclass(frozen=True)
class Row:
    seq: int
    time_min: float
    map_mmhg: float
    delivered_rate_ml_min: float
    result: IngestResult
    enacted_ml_min: float | None


def _num(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def band_text(rec: Recommendation) -> str:
    """The first forecast step's mean ± 2 sigma band, and the horizon's lowest chance-constraint bound."""
    band = rec.band_mmhg
    if band is None:
        return "-"
    lowest = min(step.lower_bound_mmhg for step in rec.horizon)
    return f"{band[0]:.1f}-{band[1]:.1f} (low {lowest:.1f})"


def reasons_text(rec: Recommendation) -> str:
    codes = [r.code for r in rec.reasons]
    codes += [cap.code for cap in rec.caps_bound if cap.code not in codes]
    if rec.fallback:
        codes.insert(0, f"FALLBACK:{rec.fallback_reason or '?'}")
    return ", ".join(codes) or "-"


def alarms_text(alarms: list[Alarm]) -> str:
    """Active alarms grouped by type and level (``artefact(warning) x3``), most urgent first."""
    counts = Counter((a.type, a.level) for a in alarms)
    ordered = sorted(counts.items(), key=lambda item: (item[0][1] != "urgent", item[0][0]))
    return ", ".join(f"{t}({lvl})" + (f" x{n}" if n > 1 else "") for (t, lvl), n in ordered) or "none"


def recommendation_text(rec: Recommendation) -> str:
    """Rate (and the controller's own), minimum margin, band, reasons and model version on one line."""
    stale = "  STALE" if rec.stale else ""
    return (
        f"rate {rec.rate_ml_min:6.1f} ml/min (controller {_num(rec.controller_rate_ml_min)})"
        f"  min margin {_num(rec.min_margin_mmhg)} mmHg  band {band_text(rec)}"
        f"  [{reasons_text(rec)}]  model {rec.model_version}{stale}"
    )


def plain_line(row: Row, alarms: list[Alarm]) -> str:
    """One line per reading, for pipes and logs."""
    head = f"seq {row.seq:>5}  t={row.time_min:7.1f} min  MAP {row.map_mmhg:6.1f} mmHg"
    rec = row.result.recommendation
    if rec is None:
        return f"{head}  warming up: {row.result.readings_needed} more readings needed"
    enacted = "" if row.enacted_ml_min is None else f"  enacted {row.enacted_ml_min:.1f}"
    return f"{head}  -> {recommendation_text(rec)}{enacted}  alarms: {alarms_text(alarms)}"


class LiveView:
    """The last ``rows`` readings with their recommendations, and the active alarms."""

    def __init__(self, session: Session, rows: int = 12) -> None:
        self.session = session
        self.rows: deque[Row] = deque(maxlen=rows)
        self.alarms: list[Alarm] = []
        self.model_version = session.model_version

    def add(self, row: Row, alarms: list[Alarm]) -> None:
        self.rows.append(row)
        self.alarms = alarms
        if row.result.recommendation is not None:
            self.model_version = row.result.recommendation.model_version

    def render(self) -> RenderableType:
        s = self.session
        title = (
            f"{s.patient_label} · session {s.id} · {s.controller} · target {s.target_map_mmhg:g} / "
            f"floor {s.floor_map_mmhg:g} mmHg · {s.mode} · model {self.model_version}"
        )
        table = Table(expand=True, header_style="bold")
        for name, justify in (
            ("seq", "right"),
            ("t min", "right"),
            ("MAP", "right"),
            ("delivered", "right"),
            ("rate ml/min", "right"),
            ("controller", "right"),
            ("min margin", "right"),
            ("band mmHg (1st step ±2σ)", "left"),
            ("why", "left"),
            ("enacted", "right"),
        ):
            table.add_column(name, justify=justify)  # type: ignore[arg-type]
        for row in self.rows:
            rec = row.result.recommendation
            if rec is None:
                table.add_row(
                    str(row.seq),
                    f"{row.time_min:.1f}",
                    f"{row.map_mmhg:.1f}",
                    f"{row.delivered_rate_ml_min:.1f}",
                    Text(f"warming up ({row.result.readings_needed} more)", style="dim"),
                    "",
                    "",
                    "",
                    "",
                    "",
                )
                continue
            margin_style = "red" if (rec.min_margin_mmhg or 0.0) < 0 else "green"
            table.add_row(
                str(row.seq),
                f"{row.time_min:.1f}",
                f"{row.map_mmhg:.1f}",
                f"{row.delivered_rate_ml_min:.1f}",
                Text(f"{rec.rate_ml_min:.1f}", style="bold yellow" if rec.fallback else "bold"),
                _num(rec.controller_rate_ml_min),
                Text(_num(rec.min_margin_mmhg), style=margin_style),
                band_text(rec),
                reasons_text(rec),
                _num(row.enacted_ml_min),
            )
        if self.alarms:
            alarm_lines = Text()
            shown = self.alarms[-MAX_ALARM_LINES:]
            if len(self.alarms) > len(shown):
                alarm_lines.append(f"... {len(self.alarms) - len(shown)} older active alarms\n", style="red")
            for alarm in shown:
                style = "bold red" if alarm.level == "urgent" else "yellow"
                acked = f" (ack by {alarm.acknowledged_by})" if alarm.acknowledged_by else ""
                alarm_lines.append(
                    f"{alarm.id}  {alarm.type} [{alarm.level}] {alarm.message}{acked}\n", style=style
                )
            alarm_panel = Panel(alarm_lines, title="active alarms", border_style="red")
        else:
            alarm_panel = Panel(Text("none", style="green"), title="active alarms")
        return Panel(Group(table, alarm_panel), title=title)
