// control and bidirectional formatting characters of a name shown as <U+XXXX> (an uploaded name that
// starts with U+202E cannot reorder what the page shows); vpr.log.visible does the same for the CLI
const INVISIBLE = /[\u0000-\u001f\u007f-\u009f\u061c\u200b-\u200f\u202a-\u202e\u2060-\u2069\ufeff]/g;
function visible(text) {
  return String(text).replace(INVISIBLE, (c) => `<U+${c.codePointAt(0).toString(16).toUpperCase().padStart(4, "0")}>`);
}

// The page talks only to this server: no external tiles, fonts or scripts.
const $ = (id) => document.getElementById(id);
let positions = [];

let tileUrl = null;  // VPR_TILE_URL: a tile server the operator configured, or none (no network needed)
let last = { estimate: null, matches: [] };
const tiles = new Map();  // url -> Image, drawn once loaded

async function loadIndex() {
  const info = await (await fetch("/v1/index")).json();
  $("index-info").textContent = `index ${info.version}: ${info.images} images`;
  const select = $("method");  // every method this index supports, the default first
  select.replaceChildren(...info.methods.slice().sort((a, b) => (b === "fused") - (a === "fused")).map((m) => new Option(m, m)));
  tileUrl = info.tile_url || null;
  positions = (await (await fetch("/v1/positions")).json()).positions;
  drawMap(null, []);
}

// Web Mercator in unit coordinates (the world is [0, 1]^2), so tiles and points share one projection
const unitX = (lon) => lon / 360 + 0.5;
const unitY = (lat) => { const s = Math.sin(Math.max(-85, Math.min(85, lat)) * Math.PI / 180); return 0.5 - Math.log((1 + s) / (1 - s)) / (4 * Math.PI); };

function projector(points) {
  const xs = points.map((p) => unitX(p[2])), ys = points.map((p) => unitY(p[1]));
  const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  const w = $("map").width - 60, h = $("map").height - 60;
  const spanX = Math.max(x1 - x0, 1e-9), spanY = Math.max(y1 - y0, 1e-9);
  const S = Math.min(w / spanX, h / spanY, 256 * 2 ** 19);  // canvas pixels per world unit
  const ox = 30 + (w - spanX * S) / 2 - x0 * S, oy = 30 + (h - spanY * S) / 2 - y0 * S;
  const midLat = (Math.min(...points.map((p) => p[1])) + Math.max(...points.map((p) => p[1]))) / 2;
  return {
    xy: (lat, lon) => [ox + unitX(lon) * S, oy + unitY(lat) * S],
    S, ox, oy,
    metresPerPixel: 40075016.686 * Math.cos(midLat * Math.PI / 180) / S,
    latlon: (x, y) => {  // canvas pixel -> (lat, lon), for the corner labels
      const ux = (x - ox) / S, uy = (y - oy) / S;
      return [Math.atan(Math.sinh(Math.PI * (1 - 2 * uy))) * 180 / Math.PI, (ux - 0.5) * 360];
    },
  };
}

function drawTiles(ctx, p) {
  const z = Math.max(0, Math.min(19, Math.floor(Math.log2(p.S / 256))));
  const n = 2 ** z, size = p.S / n, W = $("map").width, H = $("map").height;
  for (let tx = Math.floor(-p.ox / size); tx * size + p.ox < W; tx++) {
    for (let ty = Math.floor(-p.oy / size); ty * size + p.oy < H; ty++) {
      if (tx < 0 || ty < 0 || tx >= n || ty >= n) continue;
      const url = tileUrl.replace("{z}", z).replace("{x}", tx).replace("{y}", ty);
      let img = tiles.get(url);
      if (!img) {
        img = new Image(); img.onload = () => drawMap(last.estimate, last.matches); img.src = url; tiles.set(url, img);
      }
      if (img.complete && img.naturalWidth) ctx.drawImage(img, p.ox + tx * size, p.oy + ty * size, size, size);
    }
  }
}

function niceLength(m) {  // the largest 1, 2 or 5 x 10^k metres not above m
  const k = 10 ** Math.floor(Math.log10(m));
  return [5, 2, 1].map((f) => f * k).find((v) => v <= m) || k;
}

function drawFrame(ctx, p) {
  const W = $("map").width, H = $("map").height;
  ctx.font = "11px system-ui, sans-serif"; ctx.fillStyle = "#333"; ctx.strokeStyle = "#333"; ctx.lineWidth = 2;
  // scale bar, bottom left
  const metres = niceLength(p.metresPerPixel * W / 4), px = metres / p.metresPerPixel;
  ctx.beginPath(); ctx.moveTo(12, H - 14); ctx.lineTo(12 + px, H - 14);
  ctx.moveTo(12, H - 19); ctx.lineTo(12, H - 9); ctx.moveTo(12 + px, H - 19); ctx.lineTo(12 + px, H - 9); ctx.stroke();
  ctx.fillText(metres >= 1000 ? `${metres / 1000} km` : `${metres} m`, 16 + px, H - 10);
  $("map").dataset.scale = `${metres} m`;
  // north arrow, top right (Web Mercator: north is up)
  ctx.beginPath(); ctx.moveTo(W - 20, 12); ctx.lineTo(W - 26, 30); ctx.lineTo(W - 20, 25); ctx.lineTo(W - 14, 30); ctx.closePath(); ctx.fill();
  ctx.fillText("N", W - 24, 42);
  // the corners' coordinates, as axes
  const [latTop, lonLeft] = p.latlon(0, 0), [latBottom, lonRight] = p.latlon(W, H);
  ctx.fillStyle = "#666";
  ctx.fillText(`${latTop.toFixed(5)}, ${lonLeft.toFixed(5)}`, 4, 12);
  const br = `${latBottom.toFixed(5)}, ${lonRight.toFixed(5)}`;
  ctx.fillText(br, W - ctx.measureText(br).width - 4, H - 28);
  if (tileUrl) { const host = new URL(tileUrl.replace(/[{}]/g, "")).host; ctx.fillText(`tiles: ${host}`, 4, H - 28); }
}

function drawMap(estimate, matches) {
  last = { estimate, matches };
  const ctx = $("map").getContext("2d");
  ctx.clearRect(0, 0, $("map").width, $("map").height);
  const pts = positions.concat(estimate ? [[-1, estimate.lat, estimate.lon]] : []);
  if (!pts.length) { ctx.fillText("no database positions: this index answers similar images only", 20, 20); return; }
  const p = projector(pts);
  if (tileUrl) drawTiles(ctx, p);
  ctx.fillStyle = "#99a";
  for (const [, lat, lon] of positions) { const [x, y] = p.xy(lat, lon); ctx.fillRect(x - 1.5, y - 1.5, 3, 3); }
  ctx.fillStyle = "#1565c0";
  for (const m of matches) {
    if (m.lat === null) continue;
    const [x, y] = p.xy(m.lat, m.lon); ctx.beginPath(); ctx.arc(x, y, 4, 0, 2 * Math.PI); ctx.fill();
  }
  if (estimate) {
    const [x, y] = p.xy(estimate.lat, estimate.lon);
    ctx.strokeStyle = "#d32f2f"; ctx.lineWidth = 2; ctx.beginPath();
    ctx.arc(x, y, Math.max(6, estimate.uncertainty_m / p.metresPerPixel), 0, 2 * Math.PI); ctx.stroke();
    ctx.fillStyle = "#d32f2f"; ctx.beginPath(); ctx.arc(x, y, 3, 0, 2 * Math.PI); ctx.fill();
  }
  drawFrame(ctx, p);
}

async function query(file) {
  $("preview").src = URL.createObjectURL(file);
  $("status").textContent = "matching…"; $("status").className = "";
  $("matches").replaceChildren(); $("estimate").textContent = "";
  const form = new FormData();
  form.append("image", file);
  form.append("method", $("method").value);
  form.append("top_k", $("topk").value);
  form.append("rerank", $("rerank").checked);
  const resp = await fetch("/v1/query", { method: "POST", body: form });
  const out = await resp.json();
  if (!resp.ok) {
    $("status").textContent = `error ${resp.status}: ${typeof out.detail === "string" ? out.detail : JSON.stringify(out.detail)}`;
    $("status").className = "error"; return;
  }
  $("status").textContent = `${out.matches.length} matches, ${out.num_keypoints} keypoints, ${out.timings_ms.total.toFixed(0)} ms`;
  const e = out.estimate;
  $("estimate").textContent = e ? `estimate: ${e.lat.toFixed(6)}, ${e.lon.toFixed(6)} ± ${e.uncertainty_m.toFixed(0)} m (confidence ${e.confidence.toFixed(2)})`
                                : `no position: ${out.abstain_reason}`;
  showMatches(out.matches);
  drawMap(e, out.matches);
}

function showMatches(matches) {
  $("matches").replaceChildren();
  for (const m of matches) {
    const li = document.createElement("li");
    li.className = "match" + (m.inliers >= 12 ? " verified" : "");
    // names come from uploads: text nodes only, never HTML
    const img = document.createElement("img");
    img.src = `/v1/images/${encodeURIComponent(m.id)}/thumbnail`; img.alt = "";
    const name = document.createElement("span");
    // text nodes with a <wbr> after each separator: long names wrap between their parts, not mid-number
    const shown = visible(m.name);
    for (const part of `id ${m.id} · ${shown}`.split(/(?<=[_\-@\/])/)) name.append(part, document.createElement("wbr"));
    name.title = shown; name.className = "name";
    const inliers = m.inliers === undefined ? "" : ` · inliers ${m.inliers ?? "–"}`;
    const facts = `score ${m.score.toFixed(3)}${inliers}` + (m.distance_m !== undefined && m.distance_m !== null ? ` · ${m.distance_m.toFixed(0)} m` : "");
    li.append(img, name, document.createElement("br"), document.createTextNode(facts));
    $("matches").appendChild(li);
  }
}

function errorText(resp, out) {
  return `error ${resp.status}: ${typeof out.detail === "string" ? out.detail : JSON.stringify(out.detail)}`;
}

let playing = null;  // the session being played, or null

async function play(fileList) {
  const files = [...fileList].filter((f) => /\.(jpe?g|png|webp)$/i.test(f.name))
    .sort((a, b) => (a.webkitRelativePath || a.name).localeCompare(b.webkitRelativePath || b.name, undefined, { numeric: true }));
  if (!files.length) { $("status").textContent = "no JPEG, PNG or WebP frames picked"; $("status").className = "error"; return; }
  const form = new FormData();
  form.append("length", $("seqlen").value);
  let resp = await fetch("/v1/sessions", { method: "POST", body: form });
  let out = await resp.json();
  if (!resp.ok) { $("status").textContent = errorText(resp, out); $("status").className = "error"; return; }
  const session = playing = out;
  $("stop").disabled = false; $("estimate").textContent = "";
  for (const [i, file] of files.entries()) {
    if (playing !== session) break;
    $("preview").src = URL.createObjectURL(file);
    const frame = new FormData();
    frame.append("image", file); frame.append("top_k", $("topk").value);
    resp = await fetch(session.frames_url, { method: "POST", body: frame });
    out = await resp.json();
    if (!resp.ok) { $("status").textContent = `frame ${i + 1} (${file.name}): ${errorText(resp, out)}`; $("status").className = "error"; continue; }
    const best = out.matches[0];
    $("status").className = "";
    $("status").textContent = `frame ${i + 1}/${files.length}: ` + (best ? `id ${best.id} sequence score ${best.score.toFixed(2)} over ${out.sequence_frames} frames` : "no match");
    showMatches(out.matches);
    drawMap(out.position ? { ...out.position, uncertainty_m: 0 } : null, out.matches);
  }
  await fetch(`/v1/sessions/${encodeURIComponent(session.id)}`, { method: "DELETE" });
  if (playing === session) { playing = null; $("stop").disabled = true; }
}

$("frames").addEventListener("change", (ev) => ev.target.files.length && play(ev.target.files));
$("frames-dir").addEventListener("change", (ev) => ev.target.files.length && play(ev.target.files));
$("stop").addEventListener("click", () => { playing = null; $("stop").disabled = true; });
$("file").addEventListener("change", (ev) => ev.target.files[0] && query(ev.target.files[0]));
const drop = $("drop");
drop.addEventListener("dragover", (ev) => { ev.preventDefault(); drop.classList.add("over"); });
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", (ev) => { ev.preventDefault(); drop.classList.remove("over"); ev.dataTransfer.files[0] && query(ev.dataTransfer.files[0]); });
loadIndex();
