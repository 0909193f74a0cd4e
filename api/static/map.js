// mollsvc map viewer: imagery, prior cost, sigma and confidence tiles, training examples and
// the vehicle track of one mission; refreshes the learned layers when the model changes.
"use strict";
const base = new URL(".", window.location.href);
const api = (path) => new URL(path, base).toString();
// a tile URL template: URL() percent-encodes the {z}/{x}/{y} placeholders Leaflet fills in
const template = (path) => api(path).replace(/%7B/g, "{").replace(/%7D/g, "}");
const tokenBox = document.getElementById("token");
const missionBox = document.getElementById("mission");
const statusBox = document.getElementById("status");
const legend = document.getElementById("legend");
tokenBox.value = localStorage.getItem("mollsvc-token") || "";

function auth(url) {
  const token = tokenBox.value.trim();
  return token ? url + (url.includes("?") ? "&" : "?") + "access_token=" + encodeURIComponent(token) : url;
}
async function getJSON(path) {
  const response = await fetch(auth(api(path)));
  if (!response.ok) throw new Error(path + ": " + response.status);
  return response.json();
}

// integer zooms: tile layers ask for the zoom the map is at, and tiles exist at integers only
const map = L.map("map", { zoomSnap: 1 });
map.setView([0, 0], 2);
const control = L.control.layers(null, null, { collapsed: false }).addTo(map);
let layers = {}, current = null, version = -1, timer = null;

function tileLayer(path, opts) {
  return L.tileLayer(auth(template(path)), Object.assign({ tileSize: 256, maxNativeZoom: opts.maxzoom,
    maxZoom: opts.maxzoom + 3, minZoom: 0, bounds: opts.bounds }, opts));
}

function clearLayers() {
  for (const layer of Object.values(layers)) { control.removeLayer(layer); map.removeLayer(layer); }
  layers = {};
}

async function showMission(id) {
  clearLayers();
  if (timer) clearInterval(timer);
  current = id; version = -1;
  if (!id) return;
  const mission = await getJSON("missions/" + id);
  const tj = await getJSON("missions/" + id + "/tilejson.json");
  const b = tj.bounds;
  const bounds = L.latLngBounds([b[1], b[0]], [b[3], b[2]]);
  const opts = { maxzoom: tj.maxzoom, bounds: bounds };
  const scenePath = "scenes/" + mission.scene + "/tiles/WebMercatorQuad/{z}/{x}/{y}.png?layer=image";
  layers["imagery"] = tileLayer(scenePath, opts).addTo(map);
  for (const name of ["cost", "sigma", "confidence"]) {
    layers[name] = tileLayer("missions/" + id + "/tiles/WebMercatorQuad/{z}/{x}/{y}.png?layer=" +
      name + "&v=0", Object.assign({ opacity: 0.6 }, opts));
  }
  layers["cost"].addTo(map);
  layers["examples"] = L.layerGroup().addTo(map);
  layers["track"] = L.layerGroup().addTo(map);
  control.addBaseLayer(layers["imagery"], "imagery");
  for (const name of ["cost", "sigma", "confidence", "examples", "track"]) {
    control.addOverlay(layers[name], name);
  }
  map.fitBounds(bounds);
  legend.src = auth(api("legend/cost.png"));
  await refresh();
  timer = setInterval(refresh, 2000);
}

function costColour(logCost) {
  const t = Math.max(0, Math.min(1, (logCost - Math.log(16)) / (Math.log(65535) - Math.log(16))));
  return "hsl(" + Math.round(120 * (1 - t)) + ", 90%, " + Math.round(45 - 30 * t) + "%)";
}

async function refresh() {
  if (!current) return;
  const id = current;
  const mission = await getJSON("missions/" + id);
  statusBox.textContent = "scene " + mission.scene + "\nmodel version " + mission.model_version +
    "\n" + mission.examples + " examples, " + mission.samples_received + " samples";
  if (mission.model_version === version || id !== current) return;
  version = mission.model_version;
  for (const name of ["cost", "sigma", "confidence"]) {
    layers[name].setUrl(auth(template("missions/" + id + "/tiles/WebMercatorQuad/{z}/{x}/{y}.png?layer=" +
      name + "&v=" + version)));
  }
  const examples = await getJSON("missions/" + id + "/examples.geojson?limit=3000");
  layers["examples"].clearLayers();
  L.geoJSON(examples, { pointToLayer: (f, ll) => L.circleMarker(ll, { radius: 2, weight: 0,
    fillOpacity: 0.9, fillColor: costColour(f.properties.log_cost) }) }).addTo(layers["examples"]);
  const track = await getJSON("missions/" + id + "/track.geojson");
  layers["track"].clearLayers();
  if (track.geometry) L.geoJSON(track, { style: { color: "#1e40ff", weight: 3 } }).addTo(layers["track"]);
}

map.on("overlayadd", (e) => {
  if (["cost", "sigma", "confidence"].includes(e.name)) legend.src = auth(api("legend/" + e.name + ".png"));
});
missionBox.addEventListener("change", () => showMission(missionBox.value).catch(report));
tokenBox.addEventListener("change", () => { localStorage.setItem("mollsvc-token", tokenBox.value); load(); });
function report(err) { statusBox.textContent = String(err); }

async function load() {
  try {
    const ids = await getJSON("missions");
    missionBox.innerHTML = '<option value="">—</option>' + ids.map((m) => '<option>' + m + '</option>').join("");
    const wanted = new URLSearchParams(window.location.search).get("mission") || ids[ids.length - 1];
    if (wanted) { missionBox.value = wanted; await showMission(wanted); }
    else statusBox.textContent = "no missions yet";
  } catch (err) { report(err); }
}
load();
