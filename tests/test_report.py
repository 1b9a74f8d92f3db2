"""The HTML report in a real headless Chromium: loads without console errors, has the
grid, and the 3-D view draws points."""

import shutil
import subprocess
import sys

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")


def test_report_in_headless_chromium(demo_dir, tmp_path):
    if not (CHROMIUM and DRIVER):
        pytest.fail("the browser test needs Debian's chromium and chromium-driver (setup.sh installs them)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    out = tmp_path / "report"
    r = subprocess.run([sys.executable, "-m", "doughbuild.cli", "report", "--out", str(out),
                        "-p", str(demo_dir / "pipeline.yaml")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              "--no-first-run", "--disable-quic", f"--user-data-dir={tmp_path / 'profile'}"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(DRIVER), options=opts)
    try:
        driver.get((out / "index.html").as_uri())
        rows = driver.find_elements(By.CSS_SELECTOR, "#grid tbody tr")
        assert len(rows) >= 3  # the dataset row, the session, and the episodes
        assert "s00_e000" in driver.find_element(By.ID, "grid").text
        assert driver.find_elements(By.CSS_SELECTOR, "#grid td.fresh")
        canvas = driver.find_element(By.ID, "view")
        assert int(canvas.get_attribute("data-rendered")) > 500
        Select(driver.find_element(By.ID, "stage")).select_by_visible_text("fps_volume")
        assert int(canvas.get_attribute("data-rendered")) == 1024
        painted = driver.execute_script(
            "const c = document.getElementById('view'), d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
            "let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i] < 250 || d[i + 1] < 250) n++; return n;")
        assert painted > 1000
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == []
        imgs = driver.execute_script("return [...document.images].map(i => i.naturalWidth)")
        assert imgs and min(imgs) > 0  # every thumbnail loaded
    finally:
        driver.quit()
