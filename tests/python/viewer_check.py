"""The viewer in a real browser: headless Chromium driven by Playwright.

Run by tests/app/pictures.rs against a real server that holds a succeeded
job. It loads /jobs/{id} and checks what the page drew against the job's
own result (fetched here over the API): the measured tip path has one
position per frame, the shape has one position per joint and is frame 0's,
the slider moves it to another frame, Play advances it, and the four
pictures load. It also checks that / lists the job and that a CSV dropped
on /upload becomes a job the page follows to its end. Screenshots go to
the directory given. Prints one JSON line of what it saw.

usage: viewer_check.py BASE_URL JOB_ID CHROMIUM SCREENSHOT_DIR CSV_FILE
"""

import json
import sys
import urllib.request

from playwright.sync_api import sync_playwright

base, job_id, chromium, shots, csv_file = sys.argv[1:6]
result = json.load(urllib.request.urlopen(f"{base}/v1/jobs/{job_id}/result"))
frames = result["frames"]


def points(page, selector):
    text = page.get_attribute(selector, "points") or ""
    return [tuple(float(v) for v in p.split(",")) for p in text.split()]


def near(a, b):
    return len(a) == len(b) and all(abs(p[0] - q[0]) < 1e-9 and abs(p[1] - q[1]) < 1e-9 for p, q in zip(a, b))


seen = {}
with sync_playwright() as p:
    browser = p.chromium.launch(
        executable_path=chromium,
        args=["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync"],
    )
    page = browser.new_page(viewport={"width": 1200, "height": 1500})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{base}/jobs/{job_id}")
    page.wait_for_selector("#shape[data-frame='0']", state="attached", timeout=30000)

    measured = points(page, "#measured")
    shape0 = points(page, "#shape")
    seen["measured_points"] = len(measured)
    seen["frames"] = len(frames)
    seen["shape_points"] = len(shape0)
    seen["shape_is_frame_0"] = near(shape0, [tuple(j) for j in frames[0]["joints"]])
    seen["measured_is_targets"] = near(measured, [tuple(f["target"]) for f in frames])

    last = len(frames) - 1
    page.eval_on_selector("#slider", f"el => {{ el.value = {last}; el.dispatchEvent(new Event('input')); }}")
    seen["slider_frame"] = int(page.get_attribute("#shape", "data-frame"))
    seen["slider_shape_is_last"] = near(points(page, "#shape"), [tuple(j) for j in frames[last]["joints"]])

    page.eval_on_selector("#slider", "el => { el.value = 0; el.dispatchEvent(new Event('input')); }")
    page.click("#play")
    page.wait_for_function("() => Number(document.querySelector('#shape').dataset.frame) > 0", timeout=10000)
    seen["played_to"] = int(page.get_attribute("#shape", "data-frame"))

    page.wait_for_function(
        "() => [...document.querySelectorAll('#plots img')].length === 4 && "
        "[...document.querySelectorAll('#plots img')].every(i => i.complete && i.naturalWidth > 0)",
        timeout=30000,
    )
    seen["plots_loaded"] = page.eval_on_selector_all("#plots img", "els => els.map(e => e.dataset.kind)")
    seen["figures"] = page.inner_text("#figures")
    page.screenshot(path=f"{shots}/viewer-job.png", full_page=True)

    page.goto(f"{base}/")
    page.wait_for_selector(f"a[href='/jobs/{job_id}']", state="attached", timeout=10000)
    seen["listed"] = True
    page.screenshot(path=f"{shots}/viewer-jobs.png")

    page.goto(f"{base}/upload")
    page.set_input_files("#file", csv_file)
    page.wait_for_url(f"{base}/jobs/*", timeout=15000)
    seen["uploaded_job"] = page.url.rsplit("/", 1)[1]
    page.wait_for_selector("#status.status-succeeded", state="attached", timeout=60000)
    page.wait_for_selector("#shape[data-frame='0']", state="attached", timeout=30000)
    seen["uploaded_succeeded"] = True
    seen["page_errors"] = errors
    browser.close()

print(json.dumps(seen))
