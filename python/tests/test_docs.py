"""Every Python example of docs/python.md runs as written, in order, from the
repository root."""

import re

from helpers import ROOT


def test_docs_examples_run(monkeypatch):
    text = (ROOT / "docs" / "python.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.DOTALL)
    assert len(blocks) >= 3, "docs/python.md lost its examples"
    monkeypatch.chdir(ROOT)
    scope = {"__name__": "docs_python_md"}
    for i, code in enumerate(blocks):
        # The page's own examples, run as a reader would paste them.
        exec(compile(code, f"docs/python.md block {i + 1}", "exec"), scope)  # noqa: S102
