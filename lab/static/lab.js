// cookstate lab: the page. Every number comes from the server (the Python API the CLI calls); this file only
// draws them and sends what the designer chose. Controls carry data-testid names (the README lists them).
"use strict";

// the calibrated prompt's colour is the debug view's first series colour (the frame panel draws that series);
// the other curves take colours apart from it
const CALIBRATED = "#ffc800";
const PALETTE = ["#0a84ff", "#30c030", "#e060e0", "#00b8b8", "#8080ff", "#a0a0a0", "#c08040", "#ff80a0"];
const TIME_DIGITS = 2; // the command line's: "detected at t=1.23 s"
const token = new URLSearchParams(location.search).get("token");
const lab = {
  state: null,
  shown: [], // labels of the prompts whose curves are drawn, in the order they were added
  names: {}, // label -> what the page shows for it (CHANGE:STYLE, or the positive sentence)
  sentences: {}, // label -> {positive, negative} (null where only the name is known)
  pairs: [], // the sentence pairs added on this page, [{positive, negative}]: what a reload adds again
  annotated: {}, // run index -> the annotated time typed for it (the reference's is the "at" field)
  curves: {}, // label -> [{run, region, p_pos, sma}]
  moment: null, // the last /api/moment answer
  charts: [],
  cards: [],
};
window.cookstateLab = lab; // for scripts and tests: the state the page draws

const $ = (id) => document.getElementById(id);
let busy = 0;

function showError(where, message) {
  where.textContent = message || "";
  where.hidden = !message;
}

// a request; a refusal is shown in `where` (an error box beside the control concerned) and thrown
async function api(path, body, where = $("error")) {
  busy += 1;
  $("busy").hidden = false;
  try {
    const headers = { "content-type": "application/json" };
    if (token) headers["x-cookstate-token"] = token;
    const response = await fetch(path, body === undefined ? { headers } : {
      method: "POST", headers, body: JSON.stringify(body),
    });
    const answer = await response.json();
    if (!response.ok) throw new Error(answer.error || response.statusText);
    showError(where, "");
    return answer;
  } catch (error) {
    showError(where, error.message);
    throw error;
  } finally {
    busy -= 1;
    $("busy").hidden = busy === 0;
  }
}

// an event handler that awaits the server: a refusal is shown by api() in the error banner, not thrown further
function on(node, event, handler) {
  node.addEventListener(event, (e) => { handler(e).catch(() => {}); });
}

function element(tag, attributes = {}, text = "") {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attributes)) node.setAttribute(key, value);
  if (text) node.textContent = text;
  return node;
}

// float64 values sent as base64 of their little-endian bytes (exact; far quicker to read than JSON numbers)
function floats(base64) {
  const text = atob(base64);
  const bytes = new Uint8Array(text.length);
  for (let i = 0; i < text.length; i += 1) bytes[i] = text.charCodeAt(i);
  return Array.from(new Float64Array(bytes.buffer));
}

function fmt(value, digits = TIME_DIGITS) {
  return value === null || value === undefined ? "NA" : value.toFixed(digits);
}

function signed(value) {
  return value === null || value === undefined ? "NA" : (value > 0 ? "+" : "") + value.toFixed(TIME_DIGITS);
}

// a pair as a person tells it from another: both sentences (the name alone for a prompt set without them)
function pairText(label) {
  const s = lab.sentences[label];
  return s && s.positive ? `${s.positive} | ${s.negative}` : lab.names[label] || label;
}

function pairTitle(label) {
  const s = lab.sentences[label];
  return s && s.positive ? `${label}\npositive: ${s.positive}\nnegative: ${s.negative}` : label;
}

// -- the page's state, kept in local storage (per set of runs and model), restored on a reload ---------
function storageKey() {
  return "cookstate-lab:" + lab.state.model + ":" + lab.state.runs.map((r) => r.name).join("|");
}

function remember() {
  if (!lab.state || lab.restoring) return;
  const kept = {
    pairs: lab.pairs, shown: lab.shown, at: $("at").value, reference: $("reference").value,
    region: $("region").value, prompt: $("prompt").value, window: $("window").value,
    fullWindow: $("full-window").checked, annotated: lab.annotated, saveName: $("save-name").value,
  };
  localStorage.setItem(storageKey(), JSON.stringify(kept));
}

async function restore() {
  let kept = null;
  try { kept = JSON.parse(localStorage.getItem(storageKey()) || "null"); } catch (error) { kept = null; }
  if (!kept) return false;
  lab.restoring = true;
  try {
    if (kept.window) $("window").value = kept.window;
    $("full-window").checked = kept.fullWindow !== false;
    if (kept.saveName) $("save-name").value = kept.saveName;
    lab.annotated = kept.annotated || {};
    if ([...$("reference").options].some((o) => o.value === kept.reference)) $("reference").value = kept.reference;
    if ([...$("region").options].some((o) => o.value === kept.region)) $("region").value = kept.region;
    lab.shown = [];
    for (const pair of kept.pairs || []) {
      try { showCurves(await api("api/curves", { ...pair, window: windowValue() }, $("add-error")), pair); }
      catch (error) { /* shown beside Add */ }
    }
    for (const label of kept.shown || []) {
      if (lab.shown.includes(label)) continue;
      try { showCurves(await api("api/curves", { prompt: label, window: windowValue() })); } catch (error) { /* banner */ }
    }
    lab.shown = (kept.shown || []).filter((l) => lab.shown.includes(l)).concat(lab.shown.filter((l) => !(kept.shown || []).includes(l)));
    fillPrompts();
    if ([...$("prompt").options].some((o) => o.value === kept.prompt)) $("prompt").value = kept.prompt;
    $("at").value = kept.at || "";
    for (const entry of lab.cards) entry.annotated.value = lab.annotated[entry.run.index] ?? "";
  } finally {
    lab.restoring = false;
  }
  listShown();
  drawCharts();
  await updateMoment().catch(() => {});
  return true;
}

// -- recordings ---------------------------------------------------------------------------------------
function buildRecordings() {
  const main = $("recordings");
  main.textContent = "";
  lab.cards = lab.state.runs.map((run) => {
    const card = element("section", { "data-testid": "recording", "data-run": run.name, "data-index": run.index });
    const title = element("h3", {}, run.name);
    const detected = element("span", { "data-testid": "detected", class: "detected" });
    title.append(" ", detected);
    const row = element("div", { class: "row" });
    const figure = element("figure");
    const image = element("img", { "data-testid": "frame", alt: `frame of ${run.name}` });
    const caption = element("figcaption", { "data-testid": "frame-time" });
    figure.append(image, caption);
    const chart = element("div", { class: "chart", "data-testid": "chart" });
    row.append(figure, chart);
    const scrubber = element("input", {
      "data-testid": "scrubber", type: "range", min: 0, max: Math.max(0, run.t.length - 1), value: 0, step: 1,
    });
    const annotated = element("input", { "data-testid": "annotated", type: "number", step: "any", size: 8 });
    const annotatedLabel = element("label", {}, "annotated (s) ");
    annotatedLabel.append(annotated);
    const reset = element("button", { "data-testid": "reset-zoom", type: "button", class: "chart-tools" },
      "reset zoom");
    const legend = element("div", { class: "legend" });
    const tuneChart = element("div", { class: "chart tune-chart", "data-testid": "tune-chart", hidden: "" });
    const tuneLegend = element("div", { class: "legend" });
    card.append(title, row, scrubber, annotatedLabel, reset, legend, tuneChart, tuneLegend);
    main.append(card);
    const entry = {
      run, card, image, caption, chart, scrubber, annotated, legend, detected, tuneChart, tuneLegend,
      plot: null, index: 0, timer: null, zoom: null,
    };
    scrubber.addEventListener("input", () => showFrame(entry, Number(scrubber.value)));
    on(annotated, "change", async () => {
      if (annotated.value === "") delete lab.annotated[run.index];
      else lab.annotated[run.index] = annotated.value;
      await updateMoment();
    });
    reset.addEventListener("click", () => {
      entry.zoom = null; // this chart fits its values again; the others keep their zoom
      drawCharts();
    });
    if (run.recording_problem) caption.textContent = run.recording_problem;
    else showFrame(entry, 0);
    return entry;
  });
  markReference();
}

function referenceIndex() {
  return Number($("reference").value || 0);
}

function markReference() {
  const reference = referenceIndex();
  for (const entry of lab.cards) {
    const isReference = entry.run.index === reference;
    entry.card.classList.toggle("reference", isReference);
    entry.annotated.disabled = isReference; // the reference's annotated time is the moment itself
    entry.annotated.value = isReference ? $("at").value : lab.annotated[entry.run.index] ?? "";
  }
}

function windowValue() {
  const value = $("window").value;
  return value === "" ? null : Number(value);
}

function showFrame(entry, index) {
  entry.index = index;
  entry.scrubber.value = index;
  const t = entry.run.t[index];
  if (t === undefined) return;
  entry.caption.textContent = `t = ${t.toFixed(TIME_DIGITS)} s`;
  for (const plot of lab.charts) if (plot) plot.redraw(false, false);
  if (entry.run.recording_problem) return;
  clearTimeout(entry.timer); // a scrubber dragged asks for its last position only
  entry.timer = setTimeout(async () => {
    // the frame with the page's own series drawn (the calibrated prompt on the chosen region), never the run's
    const prompt = $("prompt").value;
    const query = new URLSearchParams({ run: entry.run.index, t });
    if (prompt) {
      query.set("prompt", prompt);
      query.set("region", $("region").value);
      if (windowValue() !== null) query.set("window", windowValue());
    }
    if (token) query.set("token", token);
    try {
      const response = await fetch(`api/frame?${query}`);
      if (!response.ok) {
        entry.caption.textContent = (await response.json()).error;
        return;
      }
      const old = entry.image.src;
      entry.image.src = URL.createObjectURL(await response.blob());
      if (old.startsWith("blob:")) URL.revokeObjectURL(old);
    } catch (error) {
      entry.caption.textContent = `the frame could not be had: ${error.message}`;
    }
  }, 30);
}

function showFrames() {
  for (const entry of lab.cards) showFrame(entry, entry.index);
}

function isCalibrated(label, region) {
  return label === $("prompt").value && region === $("region").value;
}

function seriesOf(entry) {
  // uPlot's columns: t, then per (region, prompt) shown: P(positive) and its SMA
  const columns = [entry.run.t];
  const series = [{ label: "t (s)" }];
  const legend = [];
  let k = 0;
  for (const label of lab.shown) {
    for (const curve of lab.curves[label] || []) {
      if (curve.run !== entry.run.index) continue;
      const calibrated = isCalibrated(label, curve.region);
      const colour = calibrated ? CALIBRATED : PALETTE[k % PALETTE.length];
      if (!calibrated) k += 1;
      columns.push(curve.p_pos, curve.sma);
      series.push(
        { label: `${curve.region} ${lab.names[label]} P(pos)`, stroke: colour + "80", width: calibrated ? 1.5 : 1 },
        { label: `${curve.region} ${lab.names[label]} SMA`, stroke: colour, width: calibrated ? 4 : 1.5 },
      );
      legend.push({ curve, colour, label, calibrated });
    }
  }
  return { columns, series, legend };
}

// the y-axis fits the values drawn, as `cookstate plot` fits its axes (a threshold is one of the SMA's values)
function fittedRange(columns) {
  let lo = Infinity;
  let hi = -Infinity;
  for (const column of columns.slice(1)) {
    for (const v of column) {
      if (v < lo) lo = v;
      if (v > hi) hi = v;
    }
  }
  if (!Number.isFinite(lo)) return [0, 1];
  const pad = Math.max(0.005, 0.05 * (hi - lo));
  return [lo - pad, hi + pad];
}

function drawMarks(entry) {
  // threshold (horizontal), the detection and the annotated time (vertical), and the scrubber's time
  return (u) => {
    const ctx = u.ctx;
    const { left, top, width, height } = u.bbox;
    ctx.save();
    const vertical = (t, colour, dash) => {
      if (t === null || t === undefined) return;
      const x = u.valToPos(t, "x", true);
      ctx.strokeStyle = colour;
      ctx.setLineDash(dash);
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.moveTo(x, top);
      ctx.lineTo(x, top + height);
      ctx.stroke();
    };
    const moment = lab.moment;
    if (moment) {
      const y = u.valToPos(moment.threshold, "y", true);
      ctx.strokeStyle = CALIBRATED; // the calibrated prompt's own colour
      ctx.setLineDash([8, 5]);
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.moveTo(left, y);
      ctx.lineTo(left + width, y);
      ctx.stroke();
      const mine = moment.detections.find((d) => d.run === entry.run.index);
      if (mine) {
        vertical(mine.detected, CALIBRATED, []);
        vertical(mine.annotated, "#30d030", [2, 3]);
      }
    }
    vertical(entry.run.t[entry.index], "#ffffff60", [1, 2]);
    ctx.restore();
  };
}

// the time a click on sample `index` puts in the field: the command line's precision where that names the
// same sample (calibrate takes the last sample at or before it), else the sample's time exactly
function clickedTime(t, index) {
  const rounded = Number(t[index].toFixed(TIME_DIGITS));
  const next = t[index + 1];
  return rounded >= t[index] && (next === undefined || rounded < next) ? rounded : t[index];
}

// the marks (threshold, detections) drawn again; the charts built again only where the calibrated curve changed
function redrawMarks() {
  if (lab.drawnFor !== `${$("prompt").value}|${$("region").value}`) drawCharts();
  else for (const plot of lab.charts) if (plot) plot.redraw(false, false);
}

function drawCharts() {
  lab.drawnFor = `${$("prompt").value}|${$("region").value}`;
  for (const plot of lab.charts) if (plot) plot.destroy();
  lab.charts = lab.cards.map((entry) => {
    const { columns, series, legend } = seriesOf(entry);
    entry.legend.textContent = "";
    for (const { curve, colour, label, calibrated } of legend) {
      const item = element("span", {
        "data-testid": "curve", "data-run": entry.run.name, "data-region": curve.region, "data-prompt": label,
        class: "curve" + (calibrated ? " calibrated" : ""), title: pairTitle(label),
      });
      item.style.borderColor = colour;
      item.textContent = `${curve.region} · ${pairText(label)}`;
      item.values = { t: entry.run.t, p_pos: curve.p_pos, sma: curve.sma }; // exactly what is drawn
      entry.legend.append(item);
    }
    const width = Math.max(320, entry.chart.clientWidth || 640);
    const range = fittedRange(columns);
    let built = false; // a scale set from here on is the designer's zoom (a drag, or the zoom put back below)
    const plot = new uPlot({
      width, height: 220, series,
      scales: { x: { time: false }, y: { auto: false, range } },
      axes: [{ stroke: "#ccc", grid: { stroke: "#333" } }, { stroke: "#ccc", grid: { stroke: "#333" } }],
      legend: { show: false },
      cursor: { drag: { x: true, y: true, uni: 20 } }, // drag to zoom; "reset zoom" fits again
      hooks: {
        draw: [drawMarks(entry)],
        setScale: [(u, key) => {
          if (built) entry.zoom = { ...entry.zoom, [key]: [u.scales[key].min, u.scales[key].max] };
        }],
      },
    }, columns, entry.chart);
    built = true;
    // the charts are built again whenever the curves change (a prompt hidden, another region): a zoom stays
    // until its chart's "reset zoom"
    for (const [key, [min, max]] of Object.entries(entry.zoom || {})) plot.setScale(key, { min, max });
    entry.chart.dataset.yMin = String(range[0]);
    entry.chart.dataset.yMax = String(range[1]);
    plot.over.addEventListener("click", () => {
      const index = plot.cursor.idx;
      if (index === null || index === undefined) return;
      showFrame(entry, index);
      if (entry.run.index === referenceIndex()) {
        $("at").value = clickedTime(entry.run.t, index);
        updateMoment().catch(() => {});
      }
    });
    return plot;
  });
}

// -- prompts ------------------------------------------------------------------------------------------
function fillPrompts() {
  // the prompt menu holds the prompts shown, and only those: a hidden one is never the one calibrated
  const select = $("prompt");
  const chosen = select.value;
  select.textContent = "";
  for (const label of lab.shown) {
    select.append(element("option", { value: label, title: pairTitle(label) }, pairText(label)));
  }
  if (lab.shown.includes(chosen)) select.value = chosen;
}

function listShown() {
  const list = $("shown");
  list.textContent = "";
  for (const label of lab.shown) {
    const chip = element("span", { class: "chip", "data-testid": "chip", "data-prompt": label, title: pairTitle(label) });
    const s = lab.sentences[label];
    if (s && s.positive) {
      chip.append(element("span", { class: "positive" }, s.positive), " | ",
        element("span", { class: "negative" }, s.negative), " ");
    } else chip.append(lab.names[label] + " ");
    if (s && s.cut && s.cut.length) {
      chip.append(element("span", { class: "cut", "data-testid": "cut", title: s.cut.join("\n") }, "(cut at the context) "));
    }
    const hide = element("button", { "data-testid": "hide", "data-prompt": label, type: "button", title: "hide" }, "×");
    hide.addEventListener("click", () => {
      lab.shown = lab.shown.filter((l) => l !== label);
      fillPrompts();
      listShown();
      drawCharts();
      updateMoment().catch(() => {});
    });
    chip.append(hide);
    list.append(chip);
  }
}

function showCurves(answer, pair = null) {
  lab.curves[answer.prompt] = answer.curves.map((c) => ({ ...c, p_pos: floats(c.p_pos), sma: floats(c.sma) }));
  lab.names[answer.prompt] = answer.shown;
  lab.sentences[answer.prompt] = { positive: answer.positive, negative: answer.negative, cut: answer.cut || [] };
  if (pair && !lab.pairs.some((p) => p.positive === pair.positive && p.negative === pair.negative)) lab.pairs.push(pair);
  if (!lab.shown.includes(answer.prompt)) lab.shown.push(answer.prompt);
  if (lab.restoring) return;
  fillPrompts();
  $("prompt").value = answer.prompt;
  listShown();
  drawCharts();
  updateMoment().catch(() => {});
}

on($("new-pair"), "submit", async (event) => {
  event.preventDefault();
  const started = performance.now();
  const pair = { positive: $("positive").value, negative: $("negative").value };
  const answer = await api("api/curves", { ...pair, window: windowValue() }, $("add-error"));
  const arrived = performance.now();
  showCurves(answer, pair);
  $("cut-warnings").textContent = (answer.cut || []).join("\n"); // beside the sentences, not in a terminal
  const drawn = performance.now();
  await new Promise((resolve) => requestAnimationFrame(() => setTimeout(resolve, 0))); // painted
  const ms = performance.now() - started;
  const timing = $("timing");
  timing.dataset.serverMs = (1000 * answer.seconds).toFixed(1);
  timing.dataset.answerMs = (arrived - started).toFixed(1);
  timing.dataset.drawMs = (drawn - arrived).toFixed(1);
  timing.dataset.textTowerMs = (1000 * answer.text_tower_s).toFixed(1);
  timing.dataset.ms = ms.toFixed(1);
  timing.dataset.prompt = answer.prompt; // last: a script waiting for it has every figure above
  timing.textContent = `curves in ${ms.toFixed(0)} ms` +
    (answer.text_tower_s ? ` (text tower ${(1000 * answer.text_tower_s).toFixed(0)} ms of it)` : "");
});

function buildCandidates() {
  const rows = lab.state.candidates;
  $("no-candidates").hidden = rows.length > 0;
  $("candidates").hidden = rows.length === 0;
  const body = $("candidates").querySelector("tbody");
  body.textContent = "";
  for (const row of rows) {
    const tr = element("tr", { "data-testid": "candidate", "data-region": row.region, "data-prompt": row.prompt });
    if (row.best) tr.classList.add("best");
    tr.append(
      element("td", {}, row.region), element("td", {}, row.shown),
      element("td", {}, row.slope.toFixed(6)), element("td", {}, row.mean_slope.toFixed(6)),
    );
    on(tr, "click", async () => {
      $("region").value = row.region;
      showCurves(await api("api/curves", { prompt: row.prompt, window: windowValue() }));
    });
    body.append(tr);
  }
}

let sortKey = null;
let sortUp = false;
for (const th of document.querySelectorAll("#candidates th")) {
  th.addEventListener("click", () => {
    const key = th.dataset.key;
    sortUp = sortKey === key ? !sortUp : key === "region" || key === "shown";
    sortKey = key;
    const sign = sortUp ? 1 : -1;
    lab.state.candidates.sort((a, b) => (a[key] < b[key] ? -sign : a[key] > b[key] ? sign : 0));
    buildCandidates();
  });
}

// -- the moment ---------------------------------------------------------------------------------------
// what calibrate would be given, or the reason there is nothing to calibrate (no prompt shown, no time typed)
function momentRequest() {
  if (!$("prompt").value) return { missing: "add or pick a prompt first" };
  if ($("at").value === "") return { missing: "type the annotated time on the reference (or click its chart)" };
  const annotated = {};
  for (const entry of lab.cards) {
    if (entry.annotated.value !== "" && !entry.annotated.disabled) annotated[entry.run.index] = Number(entry.annotated.value);
  }
  return {
    prompt: $("prompt").value, region: $("region").value, at: Number($("at").value),
    reference: referenceIndex(), annotated, window: windowValue(), full_window: $("full-window").checked,
  };
}

// no numbers on screen but the ones of the inputs shown: a refused or missing time clears the last ones
function clearMoment() {
  lab.moment = null;
  $("threshold").textContent = "–";
  $("threshold").dataset.value = "";
  $("warnings").textContent = "";
  $("results").querySelector("tbody").textContent = "";
  for (const entry of lab.cards) {
    entry.detected.textContent = "";
    entry.detected.dataset.value = "";
  }
}

async function updateMoment() {
  markReference();
  remember();
  const request = momentRequest();
  if (request.missing) {
    clearMoment();
    showError($("moment-error"), "");
    redrawMarks();
    return;
  }
  let answer;
  try {
    answer = await api("api/moment", request, $("moment-error"));
  } catch (error) {
    clearMoment();
    redrawMarks();
    throw error;
  }
  lab.moment = answer;
  $("threshold").textContent = answer.threshold.toFixed(6);
  $("threshold").dataset.value = String(answer.threshold);
  $("warnings").textContent = answer.warnings.join("\n");
  const body = $("results").querySelector("tbody");
  body.textContent = "";
  for (const d of answer.detections) {
    const tr = element("tr", { "data-testid": "result", "data-run": d.name });
    tr.append(
      element("td", {}, d.name), element("td", { "data-testid": "detected-at" }, fmt(d.detected)),
      element("td", {}, fmt(d.annotated)), element("td", { "data-testid": "diff" }, signed(d.diff)),
    );
    body.append(tr);
    const entry = lab.cards[d.run];
    entry.detected.textContent = d.detected === null ? "not detected" : `detected at ${fmt(d.detected)} s` +
      (d.at_first_sample ? " (its first full window: the SMA starts above the threshold)" : "");
    entry.detected.dataset.value = d.detected === null ? "" : String(d.detected);
  }
  redrawMarks();
}

let shownReference = 0;
on($("reference"), "change", async () => {
  // the typed time belongs to the recording it was typed for: kept there, and the new reference's own taken
  if ($("at").value === "") delete lab.annotated[shownReference];
  else lab.annotated[shownReference] = $("at").value;
  shownReference = referenceIndex();
  $("at").value = lab.annotated[shownReference] ?? "";
  delete lab.annotated[shownReference];
  await updateMoment();
});
for (const id of ["at", "full-window"]) on($(id), "change", () => updateMoment());
on($("region"), "change", async () => {
  showFrames();
  await updateMoment();
});
on($("prompt"), "change", async () => {
  showFrames();
  await updateMoment();
});
on($("window"), "change", async () => {
  // the curves' SMA is the window's: scored again, then the moment
  for (const label of [...lab.shown]) {
    const answer = await api("api/curves", { prompt: label, window: windowValue() }, $("moment-error"));
    lab.curves[label] = answer.curves.map((c) => ({ ...c, p_pos: floats(c.p_pos), sma: floats(c.sma) }));
  }
  drawCharts();
  showFrames();
  await updateMoment();
});
$("save-name").addEventListener("change", () => remember());

on($("save"), "click", async () => {
  $("saved").textContent = "";
  const request = momentRequest();
  if (request.missing) { // nothing sent: the file would not be what the page shows
    showError($("save-error"), `nothing saved: ${request.missing}`);
    return;
  }
  const answer = await api("api/save", {
    ...request, name: $("save-name").value, overwrite: $("overwrite").checked,
  }, $("save-error"));
  $("saved").textContent = answer.path;
});

// -- the weighted ensemble: Tune (cookstate tune's own function on the server), its weights, both curves --
const ENSEMBLE = "#f4f4f4"; // apart from the palette and from the calibrated yellow (the best pair's here)

function tuneRequest() {
  const request = momentRequest();
  if (request.missing && $("at").value === "") return { missing: "type the annotated time on the reference first" };
  return {
    region: $("region").value, at: Number($("at").value), reference: referenceIndex(),
    annotated: request.annotated || {}, window: windowValue(),
    seed: Number($("tune-seed").value || 0), generations: Number($("tune-generations").value || 1),
  };
}

function weightBar(side, member) {
  const bar = element("div", {
    class: `bar ${side}`, "data-testid": "weight-bar", "data-side": side, "data-prompt": member.prompt,
    "data-weight": String(member[`w_${side}`]), title: `${side}: ${member[side]} (${member[`w_${side}`].toFixed(4)})`,
  });
  bar.style.width = `${(100 * member[`w_${side}`]).toFixed(2)}%`;
  const cell = element("td", { class: "bar-cell" });
  cell.append(bar);
  return cell;
}

function showTuned(answer) {
  lab.tuned = answer;
  const box = $("tuned");
  box.textContent = "";
  const stopped = answer.interrupted ? " (stopped: the best weights so far)" : "";
  box.append(element("p", {}, `tune ${answer.number}: J = ${answer.loss === null ? "NA" : answer.loss.toFixed(4)}` +
    `${stopped}; threshold ${answer.threshold.toFixed(6)}; best single pair (steepest worst LA slope): ` +
    pairText(answer.best) + ` (threshold ${answer.pair_threshold.toFixed(6)})`));
  if (!lab.state.semantic) {
    box.append(element("p", { class: "beside-warning" },
      "random weights: these weights and curves prove the machinery, not recognition"));
  }
  const table = element("table", { id: "weights" });
  const head = element("tr");
  head.append(element("th", {}, "pair"), element("th", {}, "positive weight"), element("th", {}, "negative weight"));
  table.append(head);
  for (const member of answer.weights) {
    const tr = element("tr", { title: `${member.prompt}\npositive: ${member.positive}\nnegative: ${member.negative}` });
    tr.append(element("td", {}, member.shown), weightBar("positive", member), weightBar("negative", member));
    table.append(tr);
  }
  box.append(table);
  if (answer.warnings.length) box.append(element("div", { class: "beside-warning" }, answer.warnings.join("\n")));
  box.dataset.best = answer.best;
  box.hidden = false;
  $("tune-save-row").hidden = false;
  drawTuneCharts();
  box.dataset.number = String(answer.number); // last: a script waiting for it finds the charts drawn
}

function drawTuneCharts() {
  const answer = lab.tuned;
  for (const plot of lab.tuneCharts || []) plot.destroy();
  lab.tuneCharts = [];
  if (!answer) return;
  for (const entry of lab.cards) {
    const mine = answer.runs.find((r) => r.run === entry.run.index);
    if (!mine) continue;
    const ensemble = { p_pos: floats(mine.ensemble.p_pos), sma: floats(mine.ensemble.sma) };
    const pair = { p_pos: floats(mine.pair.p_pos), sma: floats(mine.pair.sma) };
    entry.tuneLegend.textContent = "";
    const shown = [["ensemble", ensemble, ENSEMBLE, `${answer.region || $("region").value} · the weighted ensemble` +
      ` · detected ${fmt(mine.ensemble_detected)} s`],
    ["pair", pair, CALIBRATED, `the best single pair: ${pairText(answer.best)} · detected ${fmt(mine.pair_detected)} s`]];
    for (const [kind, values, colour, text] of shown) {
      const item = element("span", { "data-testid": "tune-curve", "data-kind": kind, "data-run": entry.run.name, class: "curve" }, text);
      item.style.borderColor = colour;
      item.values = { t: entry.run.t, ...values };
      entry.tuneLegend.append(item);
    }
    const columns = [entry.run.t, ensemble.p_pos, ensemble.sma, pair.p_pos, pair.sma];
    entry.tuneChart.hidden = false;
    const marks = (u) => {
      const ctx = u.ctx;
      const { left, top, width, height } = u.bbox;
      ctx.save();
      ctx.lineWidth = 2;
      const line = (x0, y0, x1, y1, colour, dash) => {
        ctx.strokeStyle = colour;
        ctx.setLineDash(dash);
        ctx.beginPath();
        ctx.moveTo(x0, y0);
        ctx.lineTo(x1, y1);
        ctx.stroke();
      };
      for (const [threshold, detected, colour] of [[answer.threshold, mine.ensemble_detected, ENSEMBLE],
        [answer.pair_threshold, mine.pair_detected, CALIBRATED]]) {
        const y = u.valToPos(threshold, "y", true);
        line(left, y, left + width, y, colour, [8, 5]);
        if (detected !== null) {
          const x = u.valToPos(detected, "x", true);
          line(x, top, x, top + height, colour, []);
        }
      }
      ctx.restore();
    };
    lab.tuneCharts.push(new uPlot({
      width: Math.max(320, entry.tuneChart.clientWidth || 640), height: 180,
      series: [{ label: "t (s)" },
        { label: "ensemble degree", stroke: ENSEMBLE + "80", width: 1 }, { label: "ensemble SMA", stroke: ENSEMBLE, width: 3 },
        { label: "pair P(pos)", stroke: CALIBRATED + "80", width: 1 }, { label: "pair SMA", stroke: CALIBRATED, width: 3 }],
      scales: { x: { time: false }, y: { auto: false, range: fittedRange(columns) } },
      axes: [{ stroke: "#ccc", grid: { stroke: "#333" } }, { stroke: "#ccc", grid: { stroke: "#333" } }],
      legend: { show: false },
      hooks: { draw: [marks] },
    }, columns, entry.tuneChart));
  }
}

on($("tune"), "click", async () => {
  const request = tuneRequest();
  if (request.missing) {
    showError($("tune-error"), request.missing);
    return;
  }
  $("tune").disabled = true;
  $("tune-stop").disabled = false;
  $("tune-saved").textContent = "";
  try {
    showTuned(await api("api/tune", request, $("tune-error")));
  } finally {
    $("tune").disabled = false;
    $("tune-stop").disabled = true;
  }
});
on($("tune-stop"), "click", async () => { await api("api/tune/stop", {}, $("tune-error")); });
on($("tune-save"), "click", async () => {
  $("tune-saved").textContent = "";
  const answer = await api("api/tune/save", {
    number: lab.tuned.number, name: $("tune-save-name").value, overwrite: $("tune-overwrite").checked,
  }, $("tune-save-error"));
  $("tune-saved").textContent = answer.path;
});

// -- start --------------------------------------------------------------------------------------------
async function start() {
  const state = await api("api/state");
  for (const run of state.runs) run.t = floats(run.t);
  lab.state = state;
  $("model").textContent = `model ${state.model} · saves under ${state.out_dir}`;
  $("window").value = state.window;
  $("tune-generations").value = state.tune_generations;
  if (!state.semantic) {
    $("random-weights").textContent = `RANDOM WEIGHTS: ${state.warning.replace(/^random weights: /, "")}`;
    $("random-weights").hidden = false;
  }
  for (const run of state.runs) $("reference").append(element("option", { value: run.index }, run.name));
  for (const region of state.regions) $("region").append(element("option", { value: region }, region));
  buildCandidates();
  buildRecordings();
  if (!(await restore())) {
    lab.restoring = true; // the prompts the runs were recorded with, shown at load
    try {
      for (const stored of state.stored_prompts) {
        showCurves(await api("api/curves", { prompt: stored.prompt, window: windowValue() }));
      }
    } finally {
      lab.restoring = false;
    }
    fillPrompts();
    listShown();
    drawCharts();
  }
  shownReference = referenceIndex();
  showFrames();
  document.body.dataset.ready = "true";
}
start().catch(() => {});
