#!/usr/bin/env python
"""Check the built site's source-code links: every [docs] link of a source page
(``_modules/...``) and every [source] link of a page points to an id that exists.

    python .ci/site_links.py docs/_build/html
"""

import re
import sys
from pathlib import Path


def ids_of(page: Path, cache: dict) -> set:
    if page not in cache:
        cache[page] = set(re.findall(r'id="([^"]+)"', page.read_text())) if page.exists() \
            else set()
    return cache[page]


def broken_links(root: Path) -> tuple:
    """``(number of links, [(page, href) that do not resolve])``."""
    cache, bad, n = {}, [], 0
    pages = [(p, r'class="viewcode-back" href="([^"]+)"') for p in (root / "_modules").rglob(
        "*.html")] + [(p, r'href="(_modules/[^"]+)"') for p in root.rglob("*.html")
                      if "_modules" not in p.parts]
    for page, pattern in pages:
        for href in re.findall(pattern, page.read_text()):
            n += 1
            target, _, anchor = href.partition("#")
            dest = (page.parent / target).resolve()
            if not dest.exists() or (anchor and anchor not in ids_of(dest, cache)):
                bad.append((str(page.relative_to(root)), href))
    return n, bad


if __name__ == "__main__":
    n, bad = broken_links(Path(sys.argv[1]))
    for page, href in bad:
        print(f"{page}: {href} does not resolve", file=sys.stderr)
    print(f"{n} source-code links, {len(bad)} broken")
    sys.exit(1 if bad or not n else 0)
