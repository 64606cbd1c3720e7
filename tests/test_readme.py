"""The README's Python example runs as written, and its printed numbers are consistent."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_python_example(capsys):
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## From Python"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    certified, simulated = map(float, re.findall(r"[0-9.]+", out)[:2])
    assert 0 < certified <= 1
    # 1000 loops at a vertex of Θ: the simulated frequency is not far below the certificate
    assert simulated >= certified - 0.06
