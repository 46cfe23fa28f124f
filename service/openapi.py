"""python -m service.openapi: write the app's OpenAPI document to openapi/openapi.json."""

import json
import sys
from pathlib import Path

from service.app import create_app

OUT = Path(__file__).parent.parent / "openapi" / "openapi.json"


def main() -> int:
    document = create_app(load=False).openapi()
    OUT.parent.mkdir(exist_ok=True)
    OUT.write_text(json.dumps(document, indent=2, sort_keys=True) + "\n")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
