"""The README's first-result snippet runs as printed (documentation that cannot rot silently)."""

import pathlib
import re

import torch

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_first_result_runs(capsys):
    code = re.search(r"```python\n(.*?)```", README.read_text(), re.S).group(1)
    scope: dict = {}
    exec(compile(code, str(README), "exec"), scope)
    sim = scope["sim"]
    body_q = sim.torch("body_q")
    assert torch.isfinite(body_q).all()
    assert float(body_q[:, 0, 1].min()) > 0.85  # every agent still standing after 1 s
    assert scope["sim"].diverged_agents().numel() == 0
