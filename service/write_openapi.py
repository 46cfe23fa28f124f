"""`python -m service.write_openapi`: writes the app's OpenAPI document (service/openapi.py) to
openapi/openapi.json. A module of its own, so that service/openapi.py, which the app imports,
does not import the app back."""

import json
import sys

from service.app import create_app
from service.openapi import OUT


def main() -> int:
    document = create_app(load=False).openapi()
    OUT.parent.mkdir(exist_ok=True)
    OUT.write_text(json.dumps(document, indent=2, sort_keys=True) + "\n")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
