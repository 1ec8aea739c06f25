"""The blocks every method file shares verbatim, between `# === shared: NAME ===` markers.

python -m unifloral_kit.shared_blocks algorithms/bc.py   # copy bc.py's shared blocks into every
other method file
"""

import re
import sys
from pathlib import Path

ALGORITHMS = Path(__file__).resolve().parents[1] / "algorithms"
BLOCK = re.compile(
    r"^# =+ shared: (?P<name>[\w ]+?) =+\n.*?^# =+ end shared: (?P=name)\b.*?$", re.S | re.M
)


def extract_blocks(text: str) -> dict[str, str]:
    return {m.group("name"): m.group(0) for m in BLOCK.finditer(text)}


def method_files() -> list[Path]:
    return sorted(p for p in ALGORITHMS.glob("*.py") if extract_blocks(p.read_text()))


def sync_from(source: Path) -> list[Path]:
    blocks, changed = extract_blocks(source.read_text()), []
    for path in method_files():
        text = path.read_text()
        new = BLOCK.sub(lambda m: blocks.get(m.group("name"), m.group(0)), text)
        if new != text:
            path.write_text(new)
            changed.append(path)
    return changed


if __name__ == "__main__":
    if len(sys.argv) != 2 or not extract_blocks(
        Path(sys.argv[1]).read_text() if Path(sys.argv[1]).is_file() else ""
    ):
        raise SystemExit(
            "usage: python -m unifloral_kit.shared_blocks algorithms/<method>.py (a method file "
            "whose shared blocks are copied into every other)"
        )
    for p in sync_from(Path(sys.argv[1])):
        print(f"updated {p}")
