// Headless Chromium (Debian's /usr/bin/chromium) driven by playwright-core, for the Python tests.
// Reads one JSON command per line on stdin and answers one JSON line on stdout:
//   {"op": "open", "url": U, "width": W, "height": H}   load a page      -> {"ok": true}
//   {"op": "eval", "js": "expression"}                    evaluate in it   -> {"ok": true, "value": V}
//   {"op": "shot", "path": P}                             PNG screenshot   -> {"ok": true}
// Errors answer {"ok": false, "error": "..."}; stdin closing ends the browser.
// Usage: node tests/js/browser.cjs [CHROMIUM]
"use strict";
const fs = require("fs");
const os = require("os");
const path = require("path");
const readline = require("readline");
const { chromium } = require("playwright-core");

async function main() {
  const profile = fs.mkdtempSync(path.join(os.tmpdir(), "bifrost-chromium-"));
  // A fresh, empty profile (playwright's persistent context is its --user-data-dir).
  const browser = await chromium.launchPersistentContext(profile, {
    executablePath: process.argv[2] || "/usr/bin/chromium",
    headless: true,
    args: [
      "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
      "--disable-background-networking", "--disable-component-update", "--disable-sync",
      "--enable-unsafe-swiftshader",
    ],
  });
  let page = null;
  const answer = (obj) => process.stdout.write(JSON.stringify(obj) + "\n");
  const rl = readline.createInterface({ input: process.stdin });
  try {
    for await (const line of rl) {
      if (!line.trim()) continue;
      try {
        const cmd = JSON.parse(line);
        if (cmd.op === "open") {
          page = await browser.newPage();
          await page.setViewportSize({ width: cmd.width, height: cmd.height });
          await page.goto(cmd.url, { waitUntil: "load" });
          answer({ ok: true });
        } else if (cmd.op === "eval") {
          answer({ ok: true, value: await page.evaluate(cmd.js) });
        } else if (cmd.op === "shot") {
          await page.screenshot({ path: cmd.path });
          answer({ ok: true });
        } else {
          answer({ ok: false, error: `unknown op ${cmd.op}` });
        }
      } catch (err) {
        answer({ ok: false, error: String(err) });
      }
    }
  } finally {
    await browser.close();
    fs.rmSync(profile, { recursive: true, force: true });
  }
}

main().catch((err) => { console.error(err); process.exit(1); });
