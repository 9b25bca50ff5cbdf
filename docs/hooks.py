"""mkdocs hook: every public name of `skeljax` must be documented in `docs/api/`.

`mkdocs build --strict` turns the warning into a failure, so a name added to `skeljax/__init__.py`
without a `::: module.Name` line in an API page fails CI (`.ci/run`).
"""

import logging
import re
from pathlib import Path

log = logging.getLogger("mkdocs.hooks.api_coverage")


def on_pre_build(config, **kwargs):
    import skeljax  # lazy: reads the export table, imports no JAX

    api = Path(config["docs_dir"]) / "api"
    text = "\n".join(p.read_text() for p in sorted(api.glob("*.md")))
    documented = set(re.findall(r"^::: [\w.]*?\.?(\w+)\s*$", text, flags=re.M))
    documented |= set(re.findall(r"`skeljax\.(\w+) = ", text))  # constants documented in prose
    missing = sorted(name for name in skeljax._LAZY if name not in documented)
    if missing:
        log.warning(
            "public names of skeljax not in the API reference (add `::: <module>.<name>` to a page of docs/api/): %s",
            ", ".join(missing),
        )
