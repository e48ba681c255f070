"""``gonio bench paper-blocks``: the seed's ``paper`` method at several block shapes.

The seed paper samples and solves block by block but its block shape is a
free choice; this bench documents ours (``paper.DEFAULT_PAPER_BLOCK``) by
running the baseline at several shapes.  As in the seed, each shape is used
both to draw the samples (each block gets its share of the total) and to
reconstruct, so the sample count is the same for every shape.

Results go to ``paper_blocks.json`` / ``paper_blocks.md``, rewritten after
every trial; ``resume=True`` keeps what is already recorded.
"""

from __future__ import annotations

import math

from ..reconstruction.paper import DEFAULT_PAPER_BLOCK
from ..reconstruction.sampling import percent
from ..reconstruction.trial import format_block, run_trial
from . import common
from .common import fmt, markdown_table, mean

NAME = "paper_blocks"
METHOD = "paper"
DEFAULT_MATERIALS = ("dark-red-paint", "chrome-steel")
DEFAULT_RATE = 0.05
DEFAULT_BLOCKS = ((6, 6, 6), (8, 8, 8), (10, 10, 10), (10, 10, 20), (15, 15, 15))
#: The dense DCT basis of a block has (cells per block)^2 float64 entries, and every
#: worker process of ``paper`` builds its own; refuse blocks whose basis exceeds this.
MAX_BASIS_BYTES = 1e9


def _key(record):
    return (record["material"], record["paper_block"], int(record["seed"]))


def check_block(block):
    """Refuse blocks whose dense DCT basis (what ``paper`` builds per block) would not fit in memory."""
    cells = math.prod(block)
    need = cells * cells * 8
    if need > MAX_BASIS_BYTES:
        raise common.BenchError(
            f"block {format_block(block)} has {cells} cells: the paper method's dense DCT basis "
            f"would need {need / 1e9:.1f} GB per worker process; use blocks of at most "
            f"{int(math.sqrt(MAX_BASIS_BYTES / 8))} cells (e.g. 15x15x15)")
    return tuple(block)


def run(*, merl_dir, materials=DEFAULT_MATERIALS, rate=DEFAULT_RATE, blocks=DEFAULT_BLOCKS, seeds=1,
        out=common.DEFAULT_OUT, command="gonio bench paper-blocks", resume=False,
        trial=None, load=None) -> dict:
    """Run ``paper`` at each block shape on each material and write the report.

    Parameters are as for :func:`gonio.bench.paper_table.run`; ``blocks``
    is a sequence of 3-tuples.
    """
    materials = list(materials)
    trial = run_trial if trial is None else trial
    blocks = [check_block(tuple(int(b) for b in block)) for block in blocks]
    if seeds < 1:
        raise common.BenchError(f"--seeds {seeds}: need at least 1 seed")
    if load is None:
        for name in dict.fromkeys(materials):  # every table first: a bad name fails now
            common.table_path(name, merl_dir)

        def load(name):
            return common.load_table(name, merl_dir)

    files = common.ResultFiles(out, NAME)
    header = common.machine_header(command, rate=percent(rate), seeds=seeds)
    data = {
        "bench": "paper-blocks",
        "runs": [header],
        "config": {"materials": materials, "rate": rate, "blocks": [format_block(b) for b in blocks],
                   "seeds": seeds},
        "trials": [],
    }
    wanted = {(m, format_block(b), s) for m in materials for b in blocks for s in range(seeds)}
    if resume and (old := files.load()) is not None:
        if old.get("config", {}).get("rate") == rate:
            data["runs"] = list(old.get("runs", [])) + [header]
            data["trials"] = [common.restore_trial(t) for t in old.get("trials", []) if _key(t) in wanted]
    done = {_key(t) for t in data["trials"]}
    todo = [(m, b, s) for m in materials for b in blocks for s in range(seeds)
            if (m, format_block(b), s) not in done]

    def save():
        files.write(data, render_markdown(data))

    save()
    reference, current = None, None
    with common.progress_bar(total=len(todo), desc="paper-blocks", unit="trial") as bar:
        for material, block, seed in todo:
            if material != current:
                reference, current = None, material
                reference = load(material)
            with common.fraction_bar(f"{material} {format_block(block)}", position=1) as progress:
                record, _ = trial(reference, rate, seed=seed, method=METHOD, block=block, progress=progress)
            record = dict(record, material=material)
            data["trials"].append(record)
            save()
            common.log(f"{material} {format_block(block)} seed {seed}: metric 1 {fmt(record['render_psnr'])} dB, "
                       f"{record['seconds']:.1f} s")
            bar.update()
    return data


def render_markdown(data) -> str:
    """The report of :func:`run`'s data (partial data gives a partial report)."""
    config = data["config"]
    groups = {}
    for t in data["trials"]:
        groups.setdefault((t["material"], t["paper_block"]), []).append(t)
    default = format_block(DEFAULT_PAPER_BLOCK)
    out = [
        "# The `paper` baseline at several block shapes",
        "",
        common.header_markdown(data["runs"][-1], data["runs"]),
        "",
        f"`paper` at {percent(config['rate'])}, mean over {config['seeds']} seed(s). Each block shape is "
        "used both to draw the samples per block and to reconstruct, as the seed does; the sample count "
        f"is round(rate x valid cells) for every shape. gonio's default is {default} "
        "(`gonio.reconstruction.paper.DEFAULT_PAPER_BLOCK`).",
    ]
    expected = len(config["materials"]) * len(config["blocks"]) * config["seeds"]
    if len(data["trials"]) < expected:
        out += ["", f"**Partial results**: {len(data['trials'])} of {expected} trials measured so far."]
    for material in config["materials"]:
        rows = []
        for block in config["blocks"]:
            group = groups.get((material, block), [])
            rows.append([block + (" (default)" if block == default else ""),
                         fmt(mean(t["render_psnr"] for t in group)), fmt(mean(t["paper_psnr"] for t in group)),
                         fmt(mean(t["log_rmse"] for t in group), ".4f"), fmt(mean(t["seconds"] for t in group), ".1f"),
                         len(group)])
        out += ["", f"## {material}", "",
                markdown_table(["block", "Metric 1 (dB)", "Metric 2 (dB)", "Metric 3", "seconds", "seeds"], rows)]
    rows = []
    for block in config["blocks"]:
        per_material = [mean(t["render_psnr"] for t in groups[(m, block)])
                        for m in config["materials"] if (m, block) in groups]
        rows.append([block, fmt(mean(per_material)), len(per_material)])
    out += ["", "## Mean Metric 1 over the materials", "",
            markdown_table(["block", "Metric 1 (dB)", "materials"], rows)]
    return "\n".join(out)
