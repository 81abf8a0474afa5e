"""The README's worked example runs as written."""

import math
import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_worked_example_runs():
    text = README.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    result = namespace["result"]
    assert result.status_name() == "successful"
    assert float(result.metrics.max_abs_error.max()) < 1e-4
    assert bool(namespace["batch"].diverged.any()) is False
    assert math.isfinite(float(namespace["dcost"]))
