"""Regenerate the Python code for proto/curiosity/**.proto, beside the sources (or into OUT_DIR).

    python proto/generate.py            # after editing a .proto; commit the result
    python proto/generate.py OUT_DIR    # what the test uses to diff the committed code
"""

import sys
from importlib.resources import files
from pathlib import Path

from grpc_tools import protoc

PROTO_ROOT = Path(__file__).resolve().parent


def generate(out_dir: Path = PROTO_ROOT) -> list[Path]:
    sources = sorted(PROTO_ROOT.glob("curiosity/**/*.proto"))
    include = str(files("grpc_tools") / "_proto")
    args = [
        "protoc",
        f"-I{PROTO_ROOT}",
        f"-I{include}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        *[str(s.relative_to(PROTO_ROOT)) for s in sources],
    ]
    if protoc.main(args) != 0:
        raise SystemExit("protoc failed")
    return sorted(p for p in Path(out_dir).glob("curiosity/**/*") if p.suffix in (".py", ".pyi"))


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else PROTO_ROOT
    for path in generate(out):
        print(path)
