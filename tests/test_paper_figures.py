"""The paper's figures in ``bera.eval.paper`` match the paper's LaTeX tables, digit for digit."""

import os
import re

import pytest

from bera.eval import paper

TEX = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "paper", "bera.tex")
ROWS = {"No Defense": "none", "ZIP": "zip", "UNICORN": "unicorn", "BTI-DBF(P)": "bti-dbf", "SampDetox": "sampdetox",
        "SparseVLM": "sparsevlm", "DeDe": "dede", "Bera~(Ours)": "bera", "textbf{Ours}": "bera"}


def _numbers(line):
    line = re.sub(r"\\cellcolor\[HTML\]\{\w+\}", "", line)
    return [float(x) for x in re.findall(r"\d+\.\d+", line)]


def _table(tex, label):
    """The body of the table whose \\label is `label`."""
    end = tex.index(f"\\label{{{label}}}")
    return tex[tex.rindex("\\begin{table", 0, end):end]


@pytest.fixture(scope="module")
def tex():
    if not os.path.isfile(TEX):
        pytest.skip("the paper's source is not beside this checkout")
    with open(TEX) as f:
        return f.read()


def _method_rows(body):
    rows, family = [], "regress"
    for line in body.splitlines():
        if "OpenVLA" in line:
            family = "reference"
        if "DexGraspVLA" in line:
            family = "regress"
        if line.strip().startswith("%") or "&" not in line:
            continue
        name = next((m for k, m in ROWS.items() if k in line), None)
        if name:
            rows.append((family, name, _numbers(line)))
    return rows


def test_table1(tex):
    rows = _method_rows(_table(tex, "tab: comparison"))
    assert len(rows) == len(paper.TABLE1) == 16
    for family, method, nums in rows:
        assert tuple(tuple(nums[3 * i:3 * i + 3]) for i in range(4)) == paper.TABLE1[(family, method)], (family, method)


def test_ablation_and_recovery(tex):
    body = [ln for ln in _table(tex, "tab: abla1").splitlines() if "&" in ln and len(_numbers(ln)) == 5]
    order = ("bera-no-fbl", "bera-no-afm", "bera-no-decoder", "bera")
    assert [tuple(_numbers(ln)[:4]) for ln in body] == [paper.ABLATION[("regress", m)] for m in order]
    rows = _method_rows(_table(tex, "tab: rp"))
    assert {m for _, m, _ in rows} == {m for _, m in paper.RECOVERY}
    for family, method, nums in rows:
        assert tuple(nums[:4]) == paper.RECOVERY[(family, method)], method


def test_lookup():
    assert paper.lookup(paper.TABLE1, "regress", "bera", "shake_hand") == (90.00, 6.67, 91.67)
    assert paper.lookup(paper.TABLE1, "reference", "jpeg", "grasp_can") is None
