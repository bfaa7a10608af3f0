"""Pages opened in a real headless browser (Debian's chromium, which .ci/run installs): does every image load?

:func:`images_in_browser` opens a copy of an HTML page with a probe script appended. Once the page has
loaded and run its own scripts, the probe loads every image the page shows (its ``<img>`` elements) and
every image embedded in its text as a data URI (where a page such as Snakemake's report keeps the pictures
it shows on demand), and writes each one's decoded size into the page, which chromium's ``--dump-dom``
prints. The browser's console lines come back too, so a script error in the page is seen.
"""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
from pathlib import Path

DATA_URI = re.compile(r"data:image/(?:png|jpeg|gif|svg\+xml)(?:;[^,;\"']+)*;base64,[A-Za-z0-9+/=]+")
PROBE = """
<script type="application/json" id="probe-sources">%s</script>
<script>
window.addEventListener("load", () => setTimeout(async () => {
  const sources = new Set(JSON.parse(document.getElementById("probe-sources").textContent));
  for (const image of document.images) sources.add(image.src);
  const sizes = await Promise.all([...sources].map(src => new Promise(done => {
    const image = new Image();
    const name = (src.match(/^data:[^,]*;filename=([^;,]+)/) || [null, src.slice(0, 64)])[1];
    image.onload = () => done([name, image.naturalWidth, image.naturalHeight]);
    image.onerror = () => done([name, 0, 0]);
    image.src = src;
  })));
  const out = document.createElement("pre");
  out.id = "probe-sizes";
  out.textContent = JSON.stringify(sizes);
  document.body.appendChild(out);
}, 1000));
</script>
"""


def browser() -> str | None:
    """The chromium program, or None where it is not installed."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def images_in_browser(page: Path) -> tuple[list[tuple[str, int, int]], list[str]]:
    """(name, width, height) of every image of ``page`` as the browser decoded it (0 x 0: it did not load; the
    name is a data URI's ``filename=``, else the head of its source), and the browser's console lines."""
    text = page.read_text()
    probe = page.with_name(f"{page.stem}.probe.html")  # beside the page: its relative links still resolve
    probe.write_text(text + PROBE % json.dumps(sorted(set(DATA_URI.findall(text)))))
    try:
        done = subprocess.run([browser(), "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=30000",
                               "--enable-logging=stderr", "--v=0", "--dump-dom", probe.as_uri()],
                              capture_output=True, text=True, timeout=180)
    finally:
        probe.unlink()
    found = re.search(r'<pre id="probe-sizes">(.*?)</pre>', done.stdout, re.S)
    if found is None:
        raise AssertionError(f"{page}: the probe did not report (rc {done.returncode}):\n{done.stderr[-2000:]}")
    console = [line for line in done.stderr.splitlines() if "CONSOLE" in line]
    return [tuple(entry) for entry in json.loads(html.unescape(found.group(1)))], console
