"""Recording the emulator's ground truth on ``/rover/<id>/sim/truth`` into a run's MCAP log.

One mechanism for every in-process run that keeps its truth: the golden logs
(:mod:`rover_hil.replay.golden`) and the experiments (``rover_hil.experiments.run.run_scenario``).
:func:`truth_sink` registers the topic with the ``rover_hil.Truth`` JSON schema on a started
recorder, writes a metadata record :data:`TRUTH_METADATA_NAME` that says which cycles carry a
truth record (every ``every``-th, from cycle 0: the rate in Hz), and returns the sink that
:func:`rover_hil.sim.inproc.run_inprocess` calls with every truth record already relabelled to the
daemon's cycle numbers (:func:`rover_hil.sim.truth.relabel_truth`).

A truth record's ``cycle`` and ``t`` [s] are on the daemon's count (start-up dropped, from 0);
the cycle records count from 1, and cycle record ``k`` measured the state of truth record
``k - 1`` (``tests/test_replay.py`` checks it on every golden log: the wheel speeds agree to their
quantisation). ``digits`` rounds the floats of a record to that many decimals of their SI unit (a
golden log's truth: 6, i.e. 1e-6 m, rad, N, Nm, m/s, rad/s), because full-precision floats do not
compress: a 10 s run's truth is 0.63 MB of zstd chunks at full precision, 0.19 MB at 6 decimals.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rover_hil.errors import ConfigError
from rover_hil.telemetry import schemas

__all__ = ["TRUTH_DIGITS", "TRUTH_METADATA_NAME", "TRUTH_SCHEMA_NAME", "quantise", "truth_rate_hz", "truth_sink",
           "truth_topic"]

#: decimals of a committed log's truth floats (1e-6 m, rad, N, Nm, m/s, rad/s): full-precision
#: floats do not compress (a 10 s log: 0.63 MB of truth at full precision, 0.19 MB at 6 decimals);
#: the golden logs and the experiments' runs both keep this many
TRUTH_DIGITS = 6
#: JSON-schema name of the truth channel (``schemas.TRUTH_SCHEMA``'s title).
TRUTH_SCHEMA_NAME = "rover_hil.Truth"
#: MCAP metadata record that describes the truth channel: ``topic``, ``every_n_cycles``,
#: ``rate_hz`` and ``digits`` (strings, as MCAP metadata is).
TRUTH_METADATA_NAME = "rover_hil.truth"


def truth_topic(rover_id: str) -> str:
    """``/rover/<rover_id>/sim/truth``."""
    return schemas.topic(rover_id, "sim", "truth")


def truth_rate_hz(control_rate_hz: float, every: int) -> float:
    """Rate [Hz] of a truth channel that keeps every ``every``-th of ``control_rate_hz`` cycles."""
    return float(control_rate_hz) / int(every)


def quantise(value: Any, digits: int) -> Any:
    """``value`` (a JSON value: float, list, nested lists, anything else kept) with every float
    rounded to ``digits`` decimals."""
    if isinstance(value, float):
        return round(value, digits)
    if isinstance(value, list | tuple):
        return [quantise(v, digits) for v in value]
    return value


def truth_sink(rec: Any, rover_id: str, control_rate_hz: float, *, every: int = 1,
               digits: int | None = None) -> Callable[[int, int, dict[str, Any]], None]:
    """Register the truth topic on ``rec`` and return the ``truth_sink`` for ``run_inprocess``.

    Args:
        rec: a started :class:`rover_hil.recorder.writer.Recorder` (or its duck type).
        rover_id: the config's rover id (topic ``/rover/<rover_id>/sim/truth``).
        control_rate_hz: the daemon's control rate [Hz] (written into the metadata).
        every: keep the truth of cycles ``k`` with ``k % every == 0`` (1: every cycle).
        digits: round every float of a record to this many decimals (None: as computed).

    The sink ``(cycle, log_time_ns, record)`` records ``record`` (a plain-JSON dict, the daemon's
    ``cycle`` and ``t`` [s]) at ``log_time_ns``, the log time of the daemon's cycle record of the
    same number, so one clock orders both topics.
    """
    n = int(every)
    if n < 1:
        raise ConfigError(f"truth decimation every={every!r} is not valid: choose an integer >= 1")
    if digits is not None and not 0 <= int(digits) <= 17:
        raise ConfigError(f"truth digits={digits!r} is not valid: choose 0..17 or None")
    topic = truth_topic(rover_id)
    rec.register(topic, TRUTH_SCHEMA_NAME, schemas.TRUTH_SCHEMA)
    rec.write_metadata(TRUTH_METADATA_NAME, {
        "topic": topic, "every_n_cycles": str(n),
        "rate_hz": repr(truth_rate_hz(control_rate_hz, n)),
        "digits": "full" if digits is None else str(int(digits))})

    def sink(cycle: int, log_time_ns: int, record: dict[str, Any]) -> None:
        """Record the truth of daemon cycle ``cycle`` if it is one of the kept ones."""
        if cycle % n == 0:
            rec.record(topic, log_time_ns, record if digits is None else
                       {k: quantise(v, int(digits)) for k, v in record.items()})

    return sink
