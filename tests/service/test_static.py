"""service/static: the web page in a real browser (skipped without chromium)."""

import os
import shutil

import httpx
import pytest

from service.process import Server
from tests.helpers import post_image

CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")


@pytest.fixture()
def browser():
    if not (CHROMIUM and DRIVER):
        pytest.skip("Debian's chromium and chromium-driver are not installed (`make test` installs them)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-dev-shm-usage",
        "--window-size=1200,900",
    ):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(DRIVER), options=opts)
    yield driver
    driver.quit()


@pytest.fixture()
def page(browser, index_copy):
    """(browser, wait) on the page of a `vpr serve` of the city's index, once it shows the index."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    server = Server(index_copy)
    try:
        browser.get(server.url + "/")
        wait = WebDriverWait(browser, 60)
        wait.until(ec.text_to_be_present_in_element((By.ID, "index-info"), "40 images"))
        yield browser, wait
    finally:
        server.stop()


def test_upload_through_the_page_shows_matches(page, city, tmp_path):
    from selenium.webdriver.common.by import By

    browser, wait = page
    photo = sorted((city / "images" / "test" / "queries").glob("*.jpg"))[9]
    browser.find_element(By.ID, "file").send_keys(str(photo))
    wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#matches li")) == 5)
    first = browser.find_elements(By.CSS_SELECTOR, "#matches li")[0]
    assert (
        first.text.startswith("id 9 · ")
        and "inliers" in first.text
        and "verified" in first.get_attribute("class")
    )
    assert "estimate:" in browser.find_element(By.ID, "estimate").text
    wait.until(
        lambda d: d.execute_script(
            "return [...document.querySelectorAll('#matches img')].every(i => i.complete && i.naturalWidth > 0)"
        )
    )
    # the map has its scale bar (a round length) and the page a legend
    scale = browser.find_element(By.ID, "map").get_attribute("data-scale")
    assert scale is not None and int(scale.split()[0]) > 0 and scale.endswith(" m")
    assert "estimate" in browser.find_element(By.ID, "legend").text
    browser.save_screenshot(os.environ.get("VPR_SCREENSHOT", str(tmp_path / "page.png")))


def test_names_are_shown_as_text_and_every_method_is_listed(browser, city_index, city, tmp_path):
    import cv2
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    index = tmp_path / "index"
    shutil.copytree(city_index, index)
    server = Server(index)
    hostile = '<img src=x onerror="window.__xss=1">'
    try:
        photo = sorted((city / "images" / "test" / "queries").glob("*.jpg"))[4]
        flipped = tmp_path / "flipped.jpg"
        cv2.imwrite(str(flipped), cv2.flip(cv2.imread(str(photo)), 1))
        r = post_image(server.url, flipped.read_bytes(), "x.jpg", name=hostile)
        assert r.status_code == 201
        browser.get(server.url + "/")
        wait = WebDriverWait(browser, 60)
        wait.until(ec.text_to_be_present_in_element((By.ID, "index-info"), "41 images"))
        options = [o.text for o in browser.find_elements(By.CSS_SELECTOR, "#method option")]
        assert options[0] == "fused" and set(options) == {"fused", "bovw", "vlad", "learned"}
        browser.find_element(By.ID, "file").send_keys(str(flipped))
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#matches li")) == 5)
        first = browser.find_elements(By.CSS_SELECTOR, "#matches li")[0]
        assert hostile in first.text  # rendered as text
        assert browser.execute_script("return window.__xss") is None  # and never run
    finally:
        server.stop()


def test_the_page_plays_a_sequence_of_frames(page, city):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec

    browser, wait = page
    browser.find_element(By.CSS_SELECTOR, "#sequence summary").click()
    length = browser.find_element(By.ID, "seqlen")
    length.clear()
    length.send_keys("3")
    frames = sorted((city / "images" / "test" / "queries").glob("*.jpg"))[12:18]
    browser.find_element(By.ID, "frames").send_keys("\n".join(str(p) for p in frames))
    wait.until(ec.text_to_be_present_in_element((By.ID, "status"), "frame 6/6: id 17 sequence score"))
    assert "over 3 frames" in browser.find_element(By.ID, "status").text
    first = browser.find_elements(By.CSS_SELECTOR, "#matches li")[0]
    assert first.text.startswith("id 17 · ") and "inliers" not in first.text
    wait.until(lambda d: d.find_element(By.ID, "stop").get_attribute("disabled"))  # the session closed


def test_the_api_docs_render_offline_from_the_package_s_own_files(browser, index_copy):
    """/docs loads Swagger UI from the service (no CDN: this machine reaches none), so it renders on a
    closed network: the operations are listed."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    server = Server(index_copy)
    try:
        html = httpx.get(server.url + "/docs").text
        assert "cdn" not in html.lower() and "/docs/static/swagger-ui-bundle.js" in html
        browser.get(server.url + "/docs")
        wait = WebDriverWait(browser, 60)
        wait.until(ec.presence_of_element_located((By.CSS_SELECTOR, ".opblock-summary-path")))
        paths = {
            e.text.replace("\u200b", "")
            for e in browser.find_elements(By.CSS_SELECTOR, ".opblock-summary-path")
        }
        assert {"/v1/query", "/v1/images", "/v1/admin/compact"} <= paths, paths
    finally:
        server.stop()
