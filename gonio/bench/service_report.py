"""The Markdown report of ``gonio bench service`` (:mod:`gonio.bench.service`): the median pair and every pair."""

from __future__ import annotations

from ..reconstruction.sampling import percent
from . import common
from .common import fmt, markdown_table

#: Readings stored per second end to end, at least, unloaded and loaded.
TARGET_READINGS_PER_S = 300.0
#: The loaded run's poll p99, at most.
TARGET_POLL_P99_MS = 50.0
#: The loaded run's acquisition rate over the unloaded run's, at least.
TARGET_RATE_RATIO = 0.9


def render_markdown(data) -> str:
    def verdict(passed):
        return "**PASS**" if passed else "**FAIL**"

    u, lo = data["unloaded"], data["loaded"]
    metrics = lo.get("metrics") or {}

    def row(label, key, spec=".1f", target="", passed=None):
        return (label, fmt(u[key], spec), fmt(lo[key], spec), target, "" if passed is None else verdict(passed))

    rows = [
        row("readings stored / s (end to end)", "readings_per_s", ".0f", f">= {TARGET_READINGS_PER_S:.0f}",
            data["readings_passed"]),
        ("loaded / unloaded readings per second", "", fmt(data["rate_ratio"], ".1%").replace("%", " %"),
         f">= {TARGET_RATE_RATIO:.0%}".replace("%", " %"), verdict(data["ratio_passed"])),
        row("poll p50 during acquisition (ms)", "poll_p50_ms"),
        row("poll p99 during acquisition (ms)", "poll_p99_ms", target=f"<= {TARGET_POLL_P99_MS:.0f}",
            passed=data["poll_passed"]),
        row("slowest poll during acquisition (ms)", "poll_max_ms"),
        row("poll p99 while an online reconstruction ran (ms)", "poll_p99_reconstructing_ms"),
        row("poll p99 while the final table was made (ms)", "poll_p99_final_ms"),
        ("polls during acquisition (failed)", f"{u['polls_acquiring']:,} ({u['poll_failures']})",
         f"{lo['polls_acquiring']:,} ({lo['poll_failures']})", "0 failed", ""),
        row("CPU of the service process during acquisition (cores; its preview worker not counted)", "cpu_service",
            ".2f"),
        row("CPU of the simulator during acquisition (cores)", "cpu_simulator", ".2f"),
        row("CPU of the bench's clients during acquisition (cores)", "cpu_bench", ".2f"),
        row("stored event to stream, p50 (ms)", "stream_lag_p50_ms"),
        row("stored event to stream, slowest (ms)", "stream_lag_max_ms"),
        ("stream events missed, streams failed", "", f"{lo['stream_events_missed']}, {lo['streams_failed']}",
         "0, 0", verdict(data["streams_passed"])),
    ]
    pairs = data.get("pairs") or []
    medians = data.get("medians") or {}
    pair_rows = [(str(n + 1), fmt(p["unloaded_readings_per_s"], ".0f"), fmt(p["loaded_readings_per_s"], ".0f"),
                  fmt(p["rate_ratio"], ".1%").replace("%", " %"), fmt(p["loaded_poll_p99_ms"], ".1f"),
                  str(p.get("unloaded_load_average") or "–"), str(p.get("loaded_load_average") or "–"))
                 for n, p in enumerate(pairs)]
    if medians:
        pair_rows.append(("median", fmt(medians["unloaded_readings_per_s"], ".0f"),
                          fmt(medians["loaded_readings_per_s"], ".0f"),
                          fmt(medians["rate_ratio"], ".1%").replace("%", " %"),
                          fmt(medians["loaded_poll_p99_ms"], ".1f"),
                          "", ""))
    return "\n".join([
        "# The REST service under load",
        "",
        common.header_markdown(data["runs"][-1], data["runs"]),
        "",
        f"Pairs of runs, one after the other, each with a fresh `gonio serve` process: through the HTTP API a "
        f"simulator device (the service launches `gonio sim --material {data['material']} --speed 0` on a socket, "
        f"on the CPU its run thread then joins), a {percent(data['rate'])} plan ({lo['planned']:,} entries), a "
        f"run on that device with the material as its reference, started; the service reconstructs online "
        f"while it measures ({lo['online_reconstructions']} "
        f"online reconstructions, {lo['online_reconstruction_seconds']:.1f} s in all, in the loaded run). "
        f"**Unloaded**: {u['pollers']} poller polling `GET /runs/{{id}}` every {data['interval_s'] * 1000:g} ms "
        f"(load average {u['load_average_at_start']} at its start). **Loaded**: {lo['pollers']} pollers, "
        f"{data['interval_s'] * 1000:g} ms apart each, and {lo['streams']} server-sent-event streams (half "
        f"`/runs/{{id}}/events/stream`, half `/events`; {lo['stream_events']:,} stored events and "
        f"{lo['stream_progress_events']:,} progress events received) in the bench process (load average "
        f"{lo['load_average_at_start']} at its start).",
        "",
        f"Loaded acquisition: {lo['readings']:,} readings in {lo['acquisition_seconds']:.1f} s (unloaded "
        f"{u['acquisition_seconds']:.1f} s); final table {lo['final_seconds']:.1f} s later. Final table against "
        f"the truth: render PSNR {fmt(metrics.get('render_psnr'))} dB, paper PSNR "
        f"{fmt(metrics.get('paper_psnr'))} dB, log RMSE {fmt(metrics.get('log_rmse'), '.4f')}.",
        "",
        f"Every pair (an unloaded run, then a loaded one, each with fresh processes); the verdicts below are on "
        f"the medians over the {len(pairs)} pairs, the figures of the detailed table are the median pair's:",
        "",
        markdown_table(["pair", "unloaded readings / s", "loaded readings / s", "loaded / unloaded",
                        "loaded poll p99 (ms)", "load average (unloaded)", "load average (loaded)"], pair_rows),
        "",
        markdown_table(["figure (the median pair)", "unloaded", "loaded", "target", ""], rows),
        "",
        f"Target (f), poll p99 <= {TARGET_POLL_P99_MS:.0f} ms and >= {TARGET_RATE_RATIO * 100:.0f} % of the unloaded "
        f"rate under load: {verdict(data['target_f_passed'])}. All targets: {verdict(data['target_passed'])}",
    ])


