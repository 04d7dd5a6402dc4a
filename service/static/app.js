// The page talks only to this server: no external tiles, fonts or scripts.
const $ = (id) => document.getElementById(id);
let positions = [];

async function loadIndex() {
  const info = await (await fetch("/v1/index")).json();
  $("index-info").textContent = `index ${info.version}: ${info.images} images`;
  const select = $("method");  // every method this index supports, the default first
  select.replaceChildren(...info.methods.slice().sort((a, b) => (b === "fused") - (a === "fused")).map((m) => new Option(m, m)));
  positions = (await (await fetch("/v1/positions")).json()).positions;
  drawMap(null, []);
}

function projector(points) {
  const lats = points.map((p) => p[1]), lons = points.map((p) => p[2]);
  const lat0 = Math.min(...lats), lat1 = Math.max(...lats), lon0 = Math.min(...lons), lon1 = Math.max(...lons);
  const kx = Math.cos(((lat0 + lat1) / 2) * Math.PI / 180);  // local equirectangular: metres-true aspect
  const w = $("map").width - 40, h = $("map").height - 40;
  const spanX = Math.max((lon1 - lon0) * kx, 1e-9), spanY = Math.max(lat1 - lat0, 1e-9);
  const s = Math.min(w / spanX, h / spanY);
  return {
    xy: (lat, lon) => [20 + (lon - lon0) * kx * s, 20 + h - (lat - lat0) * s],
    metres: s / 111320,
  };
}

function drawMap(estimate, matches) {
  const ctx = $("map").getContext("2d");
  ctx.clearRect(0, 0, $("map").width, $("map").height);
  if (!positions.length) { ctx.fillText("no database positions", 20, 20); return; }
  const pts = positions.concat(estimate ? [[-1, estimate.lat, estimate.lon]] : []);
  const p = projector(pts);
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
    ctx.arc(x, y, Math.max(6, estimate.uncertainty_m * p.metres), 0, 2 * Math.PI); ctx.stroke();
    ctx.fillStyle = "#d32f2f"; ctx.beginPath(); ctx.arc(x, y, 3, 0, 2 * Math.PI); ctx.fill();
  }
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
  for (const m of out.matches) {
    const li = document.createElement("li");
    li.className = "match" + (m.inliers >= 12 ? " verified" : "");
    // names come from uploads: text nodes only, never HTML
    const img = document.createElement("img");
    img.src = `/v1/images/${encodeURIComponent(m.id)}/thumbnail`; img.alt = "";
    const name = document.createElement("span");
    name.textContent = `#${m.id} ${m.name}`; name.title = m.name; name.className = "name";
    const facts = `score ${m.score.toFixed(3)} · inliers ${m.inliers ?? "–"}` + (m.distance_m !== undefined && m.distance_m !== null ? ` · ${m.distance_m.toFixed(0)} m` : "");
    li.append(img, name, document.createElement("br"), document.createTextNode(facts));
    $("matches").appendChild(li);
  }
  drawMap(e, out.matches);
}

$("file").addEventListener("change", (ev) => ev.target.files[0] && query(ev.target.files[0]));
const drop = $("drop");
drop.addEventListener("dragover", (ev) => { ev.preventDefault(); drop.classList.add("over"); });
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", (ev) => { ev.preventDefault(); drop.classList.remove("over"); ev.dataTransfer.files[0] && query(ev.dataTransfer.files[0]); });
loadIndex();
