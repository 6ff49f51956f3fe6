"""`rig calibrate`: per-sensor curves from ADC counts to newtons.

``rig calibrate --port P ...`` runs the interactive session (the group's own callback, typer
``invoke_without_command=True``); ``rig calibrate fit``, ``rig calibrate reference`` and
``rig calibrate show`` are subcommands. Library code: rig/calibrate.py, dataset/calibration.py.
"""

from __future__ import annotations

from pathlib import Path

import typer

from dataset.calibration import SENSOR_NAMES, Calibration
from dataset.errors import UsageError
from dataset.settling import SettleCriterion
from rig.cli._common import err, print_json, say

calibrate_app = typer.Typer(
    name="calibrate",
    invoke_without_command=True,
    no_args_is_help=False,
    rich_markup_mode="rich",
)

DEFAULT_LOADS = "0,0.5,1,2,5,10,15"


def _check_output(output: Path | None, force: bool) -> Path:
    if output is None:
        raise UsageError("-o/--output is required: the calibration file to write, e.g. -o cal.json")
    if output.exists() and not force:
        raise UsageError(f"{output} already exists; choose another name or pass --force")
    if not output.parent.is_dir():
        raise UsageError(f"cannot write {output}: directory {output.parent} does not exist")
    return output


def _sensor_ids(items: list[str], sensors: tuple[str, ...]) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        if "=" in item:
            name, _, sid = item.partition("=")
            name = name.strip().lower()
            if name not in SENSOR_NAMES:
                raise UsageError(f"--sensor-id {item!r}: expected left=ID or right=ID")
            out[name] = sid.strip()
        elif len(sensors) == 1:
            out[sensors[0]] = item.strip()
        else:
            raise UsageError(f"--sensor-id {item!r}: with both sensors write left=ID and right=ID")
    return out


def _save(cal: Calibration, output: Path, force: bool, as_json: bool) -> None:
    from rig.calibrate import summary

    cal.save(output, overwrite=force)
    s = summary(cal)
    for name, row in s.items():
        lolo = ", ".join(f"{m} {v:.3f} N" for m, v in row["lolo_rms_N"].items())
        hyst = row["hysteresis_max_fraction"]
        hyst_txt = (f"{100 * hyst:.1f}% (band +/-{row['hysteresis_band_N']:.2f} N)"
                    if hyst else "n/a")
        say(f"[bold]{name}[/bold]: model {row['model']}, range {row['range_N'][0]:g}.."
            f"{row['range_N'][1]:g} N, leave-one-load-out RMS: {lolo}; hysteresis {hyst_txt}")
        if row["unsettled_points"]:
            say(f"[yellow]warning[/yellow]: {row['unsettled_points']} readings of the {name} "
                "sensor never met the stability criterion (kept as they were)")
    err(f"wrote {output}")
    if as_json:
        print_json({"output": str(output), "sensors": s})


@calibrate_app.callback(invoke_without_command=True)
def calibrate(
    ctx: typer.Context,
    port: str | None = typer.Option(None, "--port", "-p", help="Serial port or URL of the rig."),
    sensor: str = typer.Option("left", "--sensor", "-s", help="left, right or both."),
    loads: str = typer.Option(DEFAULT_LOADS, "--loads",
                              help="Increasing loads in N (or grams: 204g), comma separated."),
    output: Path | None = typer.Option(None, "--output", "-o", help="Calibration JSON to write."),
    yes: bool = typer.Option(False, "--yes", "-y",
                             help="Do not wait for Enter (scripted use: loads applied by a rig)."),
    settle_s: float = typer.Option(2.0, "--settle-s", help="Settled window kept per load, s."),
    max_wait_s: float = typer.Option(30.0, "--max-wait-s",
                                     help="Give up waiting for stability after this long, s."),
    no_down_pass: bool = typer.Option(False, "--no-down-pass",
                                      help="Skip the way back down (no hysteresis measured)."),
    sensor_id: list[str] = typer.Option([], "--sensor-id",
                                        help="Part label, e.g. left=FSR-A17 (repeatable)."),
    baud: int = typer.Option(115200, "--baud", help="Baud rate of a real port."),
    force: bool = typer.Option(False, "--force", help="Overwrite the output file."),
    as_json: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
) -> None:
    """Calibrate the FSRs: known loads -> a curve from ADC counts to newtons, per sensor.

    Without a subcommand: the interactive session. Place each load, press Enter, the
    reading settles, next; up through the loads and back down (hysteresis). A stability
    criterion on the MCU clock decides when a reading has settled; that window is kept.

    Example: rig calibrate --port /dev/ttyACM0 --sensor both --loads 0,0.5,1,2,5,10,15 -o cal.json

    Subcommands fit a recording instead: rig calibrate fit steps.h5 --loads loads.csv -o cal.json
    """
    if ctx.invoked_subcommand is not None:
        return
    from rig.calibrate import (
        PromptRequest,
        SessionConfig,
        calibrate_port,
        parse_loads,
        sensors_from_option,
    )

    if port is None:
        raise UsageError(
            "--port is required for an interactive calibration (e.g. rig calibrate --port "
            "/dev/ttyACM0 -o cal.json); to fit a recording use `rig calibrate fit`"
        )
    out = _check_output(output, force)
    sensors = sensors_from_option(sensor)
    config = SessionConfig(
        sensors=sensors,
        loads_N=parse_loads(loads),
        settle=SettleCriterion(window_s=settle_s, max_wait_s=max(max_wait_s, settle_s + 0.5)),
        down_pass=not no_down_pass,
        sensor_ids=_sensor_ids(sensor_id, sensors),
    )

    def prompt(req: PromptRequest) -> None:
        head = f"[{req.index}/{req.total}] {req.message}"
        if yes:
            err(head)
            return
        from rig.cli._common import err_console

        try:
            err_console.input(head + " ", markup=False)
        except EOFError as exc:
            raise UsageError("stdin closed while waiting for Enter; use --yes for scripts") from exc

    def on_measured(m) -> None:
        p = m.point
        state = f"settled after {p.settle_time_s:.1f} s" if p.settled else "[yellow]NOT settled[/]"
        say(f"    {p.load_N:6.2f} N {p.direction:4s}: {p.counts_mean:7.1f} +/- "
            f"{p.counts_std:.1f} counts ({state}, {p.n_samples} samples)")

    result = calibrate_port(port, config, prompt=prompt, on_measured=on_measured, baud=baud)
    _save(result.calibration, out, force, as_json)


@calibrate_app.command("fit")
def fit(
    recording: Path = typer.Argument(..., help="Recording (.h5) of the load steps."),
    loads: Path = typer.Option(..., "--loads",
                               help="CSV t_start_s,t_end_s,load_N[,direction,sensor]."),
    output: Path | None = typer.Option(None, "--output", "-o", help="Calibration JSON to write."),
    sensor: str = typer.Option("left", "--sensor", "-s", help="left, right or both."),
    settle_s: float = typer.Option(2.0, "--settle-s", help="Settled window per load, s."),
    sensor_id: list[str] = typer.Option([], "--sensor-id", help="Part label, e.g. left=FSR-A17."),
    force: bool = typer.Option(False, "--force", help="Overwrite the output file."),
    as_json: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
) -> None:
    """Fit from a recording plus a loads table (times in s since the first sample, MCU clock).

    Example: rig calibrate fit steps.h5 --loads loads.csv --sensor left -o cal.json
    """
    from rig.calibrate import fit_recording, sensors_from_option

    out = _check_output(output, force)
    sensors = sensors_from_option(sensor)
    cal = fit_recording(recording, loads, sensors=sensors,
                        settle=SettleCriterion(window_s=settle_s, max_wait_s=settle_s + 60.0),
                        sensor_ids=_sensor_ids(sensor_id, sensors))
    _save(cal, out, force, as_json)


@calibrate_app.command("reference")
def reference(
    recording: Path = typer.Argument(..., help="Recording (.h5) made with the load cell in place."),
    reference_csv: Path = typer.Option(..., "--reference", "-r", help="Load-cell CSV t_s,force_N."),
    output: Path | None = typer.Option(None, "--output", "-o", help="Calibration JSON to write."),
    sensor: str = typer.Option("left", "--sensor", "-s", help="left or right."),
    levels: int = typer.Option(10, "--levels", help="Force levels to bin the trace into."),
    max_lag_s: float | None = typer.Option(None, "--max-lag-s",
                                           help="Largest clock offset to search, s."),
    sensor_id: str = typer.Option("", "--sensor-id", help="Part label stored in the file."),
    force: bool = typer.Option(False, "--force", help="Overwrite the output file."),
    as_json: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
) -> None:
    """Fit one sensor against a reference force (load cell), aligned by cross-correlation.

    Example: rig calibrate reference rec.h5 --reference ref.csv --sensor left -o cal.json
    """
    from rig.calibrate import fit_reference

    out = _check_output(output, force)
    if levels < 5:
        raise UsageError(f"--levels must be >= 5, got {levels}")
    cal = fit_reference(recording, reference_csv, sensor=sensor.strip().lower(),
                        sensor_id=sensor_id, n_levels=levels, max_lag_s=max_lag_s)
    src = cal.source
    say(f"reference aligned: lag {src['lag_s']:+.3f} s, correlation {src['correlation']:.3f}")
    _save(cal, out, force, as_json)


@calibrate_app.command("show")
def show(
    calibration: Path = typer.Argument(..., help="Calibration JSON."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
) -> None:
    """Summarise a calibration file (model, range, errors, hysteresis per sensor).

    Example: rig calibrate show cal.json
    """
    from rig.calibrate import summary

    cal = Calibration.load(calibration)
    s = summary(cal)
    if as_json:
        print_json(s)
        return
    for name, row in s.items():
        c = cal.sensors[name]
        h = row["hysteresis_max_fraction"]
        typer.echo(f"{name}: id={c.sensor_id or '-'} date={c.date_utc} model={row['model']} "
                   f"range={row['range_N'][0]:g}..{row['range_N'][1]:g} N "
                   f"fit_rms={row['fit_rms_N']:.3f} N error_band={row['error_band_N']:.3f} N "
                   f"hysteresis={'n/a' if h is None else f'{100 * h:.1f}%'}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the `rig` app."""
    app.add_typer(calibrate_app, name="calibrate")
