"""The HTML report in a real headless Chromium: loads without console errors, has the
grid, and the 3-D view draws points, loading each state's clouds when it is picked. Its
data.js stays small; the grid says "N of M fresh"; timings count units restored from the run
cache; review decisions show per state."""

import json
import re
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
    from selenium.webdriver.support.ui import Select, WebDriverWait

    out = tmp_path / "report"
    r = subprocess.run([sys.executable, "-m", "doughbuild.cli", "report", "--out", str(out),
                        "-p", str(demo_dir / "pipeline.yaml")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "report" in r.stderr and "8/8" in r.stderr  # the progress bar, one step per state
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
        WebDriverWait(driver, 30).until(lambda _: int(canvas.get_attribute("data-rendered") or 0) > 500)
        Select(driver.find_element(By.ID, "stage")).select_by_visible_text("fps_volume")
        assert int(canvas.get_attribute("data-rendered")) == 1024
        Select(driver.find_element(By.ID, "state")).select_by_visible_text("s00_e001/2")  # loaded on demand
        info = driver.find_element(By.ID, "info")
        WebDriverWait(driver, 30).until(lambda _: info.text.startswith("s00_e001/2 fps_volume"))
        assert int(canvas.get_attribute("data-rendered")) == 1024 and "1024 of 1024 points" in info.text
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


def cli(demo_dir, *args, check=True):
    r = subprocess.run([sys.executable, "-m", "doughbuild.cli", *args, "-p", str(demo_dir / "pipeline.yaml")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 or not check, r.stderr
    return r


def test_report_small_data_fresh_counts_restored_timings_and_reviews(demo_dir, tmp_path):
    reviews = demo_dir / "reviews.yaml"
    assert not reviews.exists()
    try:
        cli(demo_dir, "review", "s00_e000/2", "reject", "--reason", "volume lost")
        cli(demo_dir, "review", "s00_e000/1", "--set", "mesh.poisson_depth=7")
        cli(demo_dir, "build", "-q", "-j", "2")
        cli(demo_dir, "review", "s00_e000/1", "--unset", "mesh.poisson_depth")
        back = json.loads(cli(demo_dir, "build", "-q", "--json").stdout)
        assert back["restored"] >= 4  # mesh and what reads it, from the run cache
        out = tmp_path / "report"
        info = json.loads(cli(demo_dir, "report", "--out", str(out), "--json", "--no-thumbnails").stdout)
        assert "━" not in cli(demo_dir, "report", "--out", str(tmp_path / "q"), "-q", "--no-thumbnails").stderr
    finally:
        reviews.unlink(missing_ok=True)
        cli(demo_dir, "build", "-q")
    # data.js is an index; each state's clouds are their own file (was 5.2 MB in one data.js here)
    data = (out / "data.js").read_text()
    assert info["data_js_bytes"] == len(data) < 20_000
    index = json.loads(data[data.index("=") + 1:].strip().rstrip(";"))
    assert len(index) == info["states"] == 8 and len(list((out / "clouds").glob("*.js"))) == 8
    assert all(0 < (out / v["file"]).stat().st_size < 600_000 for v in index.values())
    assert index["s00_e000/2"]["review"] == "reject" and "volume lost" in index["s00_e000/2"]["reason"]
    page = (out / "index.html").read_text()
    assert "4 of 4 fresh" in page and not re.search(r"fresh \d+/\d+", page)
    mesh = re.search(r"<tr><td>mesh</td><td>(\d+)</td><td>(\d+)</td><td>([\d.]+)</td>", page)
    assert mesh and int(mesh.group(1)) == 8 and int(mesh.group(2)) >= 1 and float(mesh.group(3)) > 0
    assert "mean (s)" in page
    row = re.search(r"<tr class='reject'><td>s00_e000/2</td><td>reject</td><td>volume lost</td>", page)
    assert row, "the rejected state shows in the review table"
