"""Put an evaluation's table (and one contact sheet) into ``docs/evaluation.md``, between
``<!-- NAME:begin -->`` and ``<!-- NAME:end -->``, from an ``evaluate --out`` folder.

Data form: ``OUT/results.csv``, ``OUT/summary.md`` (its header line) and optionally
``OUT/sheets/SHEET.png`` in; ``docs/eval/NAME.csv``, ``NAME.txt`` (the header line) and
``NAME.png`` (the sheet) copied into ``docs/eval/`` and the document's block rewritten.
The block is a pure function of those copies (:func:`block`), so a test can check the
document against them: the table is never pasted by hand.

    python tools/readme_eval.py OUT --block NAME --command "make eval" [--sheet INPUT]
"""

from __future__ import annotations

import argparse
import os
import shutil

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, "docs", "evaluation.md")


def block(name: str, docs: str, command: str, doc: str = DOC) -> str:
    """The block ``name`` of document ``doc`` from ``docs/NAME.{csv,txt,png}``."""
    from triflow.evaluation import evaluate
    rows = evaluate.read_results(os.path.join(docs, f"{name}.csv"))
    with open(os.path.join(docs, f"{name}.txt")) as fh:
        header = fh.read().strip()
    summ = evaluate.summarise(rows)
    rel = os.path.relpath(docs, os.path.dirname(os.path.abspath(doc))).replace(os.sep, "/")
    lines = [f"<!-- {name}:begin -->", f"`{command}` ({header}):", ""]
    if os.path.exists(os.path.join(docs, f"{name}.png")):
        lines += [f"![contact sheet]({rel}/{name}.png)", ""]
    lines += [evaluate.table(summ), evaluate.valence_table(summ), f"<!-- {name}:end -->"]
    return "\n".join(lines)


def replace_block(text: str, name: str, new: str) -> str:
    """``text`` with its ``name`` block replaced by ``new`` (the markers must be there)."""
    b, e = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    if text.count(b) != 1 or text.count(e) != 1:
        raise SystemExit(f"the document needs exactly one '{b}' … '{e}' block")
    i, j = text.index(b), text.index(e) + len(e)
    return text[:i] + new + text[j:]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="tools/readme_eval.py", description=__doc__.splitlines()[0])
    p.add_argument("out", help="an `python -m triflow.evaluation.evaluate --out` folder")
    p.add_argument("--block", required=True)
    p.add_argument("--command", required=True, help="the command that made OUT (shown in the document)")
    p.add_argument("--sheet", default=None, help="the input whose contact sheet is shown")
    p.add_argument("--doc", default=DOC, help="the document holding the block (default: %(default)s)")
    a = p.parse_args(argv)
    docs = os.path.join(ROOT, "docs", "eval")
    os.makedirs(docs, exist_ok=True)
    shutil.copyfile(os.path.join(a.out, "results.csv"), os.path.join(docs, f"{a.block}.csv"))
    with open(os.path.join(a.out, "summary.md")) as fh:
        header = fh.read().split("\n")[2]                           # the line under the title
    with open(os.path.join(docs, f"{a.block}.txt"), "w") as fh:
        fh.write(header.rstrip(".") + "\n")
    png = os.path.join(docs, f"{a.block}.png")
    if a.sheet:
        shutil.copyfile(os.path.join(a.out, "sheets", f"{a.sheet}.png"), png)
    elif os.path.exists(png):
        os.remove(png)
    with open(a.doc) as fh:
        text = fh.read()
    with open(a.doc, "w") as fh:
        fh.write(replace_block(text, a.block, block(a.block, docs, a.command, a.doc)))
    print(f"{a.doc}: block '{a.block}' rewritten from {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
