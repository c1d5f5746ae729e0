"""The README's Python example runs as written and is at most 20 lines."""
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _example() -> str:
    text = README.read_text()
    match = re.search(r"<!-- readme-example.*?-->\s*```python\n(.*?)```", text, re.S)
    assert match, "README.md lost its marked Python example"
    return match.group(1)


def test_example_is_short():
    assert len(_example().strip().splitlines()) <= 20


def test_example_runs_both_modes(capsys):
    exec(compile(_example(), str(README), "exec"), {})
    out = capsys.readouterr().out
    assert "torch.Size([4, 8, 2])" in out
    assert "torch.Size([4, 1, 2, 8, 4, 4])" in out  # [B, V, T_f, C, h, w] imagined latents
    assert "torch.Size([4, 8, 6])" in out  # imagined future force
