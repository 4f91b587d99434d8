// cookstate lab: the page. Every number comes from the server (the Python API the CLI calls); this file only
// draws them and sends what the designer chose. Controls carry data-testid names (the README lists them).
"use strict";

const PALETTE = ["#ffb000", "#0a84ff", "#30c030", "#e060e0", "#ff5a00", "#00b8b8", "#8080ff", "#a0a0a0"];
const token = new URLSearchParams(location.search).get("token");
const lab = {
  state: null,
  shown: [], // labels of the prompts whose curves are drawn, in the order they were added
  names: {}, // label -> what the page shows for it (CHANGE:STYLE, or the positive sentence)
  curves: {}, // label -> [{run, region, p_pos, sma}]
  moment: null, // the last /api/moment answer
  charts: [],
  cards: [],
};
window.cookstateLab = lab; // for scripts and tests: the state the page draws

const $ = (id) => document.getElementById(id);
let busy = 0;

async function api(path, body) {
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
    $("error").hidden = true;
    return answer;
  } catch (error) {
    $("error").textContent = error.message;
    $("error").hidden = false;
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

function fmt(value, digits = 1) {
  return value === null || value === undefined ? "NA" : value.toFixed(digits);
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
    const legend = element("div", { class: "legend" });
    card.append(title, row, scrubber, annotatedLabel, legend);
    main.append(card);
    const entry = { run, card, image, caption, chart, scrubber, annotated, legend, detected, plot: null, index: 0, timer: null };
    scrubber.addEventListener("input", () => showFrame(entry, Number(scrubber.value)));
    on(annotated, "change", () => updateMoment());
    if (run.recording_problem) caption.textContent = run.recording_problem;
    else showFrame(entry, 0);
    return entry;
  });
  markReference();
}

function markReference() {
  const reference = Number($("reference").value || 0);
  for (const entry of lab.cards) {
    const isReference = entry.run.index === reference;
    entry.card.classList.toggle("reference", isReference);
    entry.annotated.disabled = isReference; // the reference's annotated time is the moment itself
    if (isReference) entry.annotated.value = $("at").value;
  }
}

function showFrame(entry, index) {
  entry.index = index;
  entry.scrubber.value = index;
  const t = entry.run.t[index];
  if (t === undefined) return;
  entry.caption.textContent = `t = ${t.toFixed(2)} s`;
  for (const plot of lab.charts) if (plot) plot.redraw(false, false);
  if (entry.run.recording_problem) return;
  clearTimeout(entry.timer); // a scrubber dragged asks for its last position only
  entry.timer = setTimeout(async () => {
    const url = `api/frame?run=${entry.run.index}&t=${t}` + (token ? `&token=${encodeURIComponent(token)}` : "");
    try {
      const response = await fetch(url);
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

function seriesOf(entry) {
  // uPlot's columns: t, then per (region, prompt) shown: P(positive) and its SMA
  const columns = [entry.run.t];
  const series = [{ label: "t (s)" }];
  const legend = [];
  let k = 0;
  for (const label of lab.shown) {
    for (const curve of lab.curves[label] || []) {
      if (curve.run !== entry.run.index) continue;
      const colour = PALETTE[k % PALETTE.length];
      k += 1;
      columns.push(curve.p_pos, curve.sma);
      series.push(
        { label: `${curve.region} ${lab.names[label]} P(pos)`, stroke: colour + "80", width: 1 },
        { label: `${curve.region} ${lab.names[label]} SMA`, stroke: colour, width: 2 },
      );
      legend.push({ curve, colour, label });
    }
  }
  return { columns, series, legend };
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
      ctx.strokeStyle = "#ff3030";
      ctx.setLineDash([6, 4]);
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.moveTo(left, y);
      ctx.lineTo(left + width, y);
      ctx.stroke();
      const mine = moment.detections.find((d) => d.run === entry.run.index);
      if (mine) {
        vertical(mine.detected, "#ff3030", []);
        vertical(mine.annotated, "#30d030", [2, 3]);
      }
    }
    vertical(entry.run.t[entry.index], "#ffffff60", [1, 2]);
    ctx.restore();
  };
}

function drawCharts() {
  for (const plot of lab.charts) if (plot) plot.destroy();
  lab.charts = lab.cards.map((entry) => {
    const { columns, series, legend } = seriesOf(entry);
    entry.legend.textContent = "";
    for (const { curve, colour, label } of legend) {
      const item = element("span", {
        "data-testid": "curve", "data-run": entry.run.name, "data-region": curve.region, "data-prompt": label,
        class: "curve",
      });
      item.style.borderColor = colour;
      item.textContent = `${curve.region} · ${lab.names[label]}`;
      item.values = { t: entry.run.t, p_pos: curve.p_pos, sma: curve.sma }; // exactly what is drawn
      entry.legend.append(item);
    }
    const width = Math.max(320, entry.chart.clientWidth || 640);
    const plot = new uPlot({
      width, height: 220, series,
      scales: { x: { time: false }, y: { range: [0, 1] } },
      axes: [{ stroke: "#ccc", grid: { stroke: "#333" } }, { stroke: "#ccc", grid: { stroke: "#333" } }],
      legend: { show: false },
      cursor: { drag: { x: false, y: false } },
      hooks: { draw: [drawMarks(entry)] },
    }, columns, entry.chart);
    plot.over.addEventListener("click", () => {
      const index = plot.cursor.idx;
      if (index === null || index === undefined) return;
      showFrame(entry, index);
      if (entry.run.index === Number($("reference").value)) {
        $("at").value = entry.run.t[index]; // a sample time, exactly: what `calibrate --at` is given
        updateMoment().catch(() => {});
      }
    });
    return plot;
  });
}

// -- prompts ------------------------------------------------------------------------------------------
function listShown() {
  const list = $("shown");
  list.textContent = "";
  for (const label of lab.shown) {
    const chip = element("span", { class: "chip", "data-prompt": label }, lab.names[label] + " ");
    const hide = element("button", { "data-testid": "hide", "data-prompt": label, type: "button", title: "hide" }, "×");
    hide.addEventListener("click", () => {
      lab.shown = lab.shown.filter((l) => l !== label);
      listShown();
      drawCharts();
    });
    chip.append(hide);
    list.append(chip);
  }
}

function showCurves(answer) {
  lab.curves[answer.prompt] = answer.curves.map((c) => ({ ...c, p_pos: floats(c.p_pos), sma: floats(c.sma) }));
  lab.names[answer.prompt] = answer.shown;
  if (!lab.shown.includes(answer.prompt)) lab.shown.push(answer.prompt);
  const select = $("prompt");
  if (![...select.options].some((o) => o.value === answer.prompt)) {
    select.append(element("option", { value: answer.prompt }, answer.shown));
  }
  select.value = answer.prompt;
  listShown();
  drawCharts();
  updateMoment();
}

on($("new-pair"), "submit", async (event) => {
  event.preventDefault();
  const started = performance.now();
  const answer = await api("api/curves", { positive: $("positive").value, negative: $("negative").value });
  const arrived = performance.now();
  showCurves(answer);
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
      showCurves(await api("api/curves", { prompt: row.prompt }));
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
function momentRequest() {
  const annotated = {};
  for (const entry of lab.cards) {
    if (entry.annotated.value !== "" && !entry.annotated.disabled) annotated[entry.run.index] = Number(entry.annotated.value);
  }
  return {
    prompt: $("prompt").value, region: $("region").value, at: Number($("at").value),
    reference: Number($("reference").value), annotated,
  };
}

async function updateMoment() {
  markReference();
  if (!$("prompt").value || $("at").value === "") return;
  const answer = await api("api/moment", momentRequest());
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
      element("td", {}, fmt(d.annotated)), element("td", { "data-testid": "diff" }, fmt(d.diff)),
    );
    body.append(tr);
    const entry = lab.cards[d.run];
    entry.detected.textContent = d.detected === null ? "not detected" : `detected at ${d.detected.toFixed(2)} s`;
    entry.detected.dataset.value = d.detected === null ? "" : String(d.detected);
  }
  for (const plot of lab.charts) if (plot) plot.redraw(false, false);
}

for (const id of ["at", "region", "prompt", "reference"]) on($(id), "change", () => updateMoment());

on($("save"), "click", async () => {
  $("saved").textContent = "";
  const answer = await api("api/save", {
    ...momentRequest(), name: $("save-name").value, overwrite: $("overwrite").checked,
  });
  $("saved").textContent = answer.path;
});

// -- start --------------------------------------------------------------------------------------------
async function start() {
  const state = await api("api/state");
  for (const run of state.runs) run.t = floats(run.t);
  lab.state = state;
  $("model").textContent = `model ${state.model} · SMA window ${state.window} · saves under ${state.out_dir}`;
  if (!state.semantic) {
    $("random-weights").textContent = `RANDOM WEIGHTS: ${state.warning.replace(/^random weights: /, "")}`;
    $("random-weights").hidden = false;
  }
  for (const run of state.runs) $("reference").append(element("option", { value: run.index }, run.name));
  for (const region of state.regions) $("region").append(element("option", { value: region }, region));
  buildCandidates();
  buildRecordings();
  drawCharts();
  document.body.dataset.ready = "true";
}
start().catch(() => {});
