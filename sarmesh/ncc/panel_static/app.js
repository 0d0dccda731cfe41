"use strict";
// The panel: polls the NCC's JSON API once a second and draws fleet, map, registry and logs.
// Everything is built with textContent (never innerHTML), so nothing a robot sends can run as script.
(function () {
  const csrf = document.querySelector('meta[name="csrf-token"]').content;
  const $ = (id) => document.getElementById(id);
  const selected = new Set(); // entity ids ticked for a merge, in tick order
  const openDetails = new Set();
  let lastMap = null;
  let lastFleet = [];

  function el(tag, attrs, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === undefined || v === null || v === false) continue;
      if (k === "class") e.className = v;
      else if (k.startsWith("data-")) e.setAttribute(k, v);
      else if (k === "onclick") e.addEventListener("click", v);
      else e[k] = v;
    }
    for (const c of children) {
      if (c === null || c === undefined) continue;
      e.append(c instanceof Node ? c : document.createTextNode(String(c)));
    }
    return e;
  }

  function say(text, bad) {
    const s = $("status");
    s.textContent = text;
    s.className = bad ? "banner bad" : "banner ok";
  }

  async function get(path) {
    const r = await fetch(path, { credentials: "same-origin", headers: { Accept: "application/json" } });
    if (r.status === 401) {
      location.assign("/login");
      throw new Error("logged out");
    }
    const data = await r.json();
    if (!r.ok) throw new Error(data.error || `HTTP ${r.status}`);
    return data;
  }

  async function post(path, body) {
    const r = await fetch(path, {
      method: "POST",
      credentials: "same-origin",
      headers: { "Content-Type": "application/json", "X-CSRF-Token": csrf },
      body: JSON.stringify(body || {}),
    });
    const data = await r.json().catch(() => ({}));
    if (r.status === 401) location.assign("/login");
    if (!r.ok) throw new Error(data.error || `HTTP ${r.status}`);
    return data;
  }

  async function act(what, path, body) {
    try {
      await post(path, body);
      say(`${what}: done`, false);
    } catch (e) {
      say(`${what}: ${e.message}`, true);
    }
    refresh();
  }

  // --- fleet ---------------------------------------------------------------------------------
  function fmt(v, digits) {
    return v === null || v === undefined ? "–" : Number(v).toFixed(digits);
  }

  function renderFleet(data) {
    lastFleet = data.robots;
    const tbody = $("fleet").tBodies[0];
    tbody.replaceChildren(
      ...data.robots.map((r) => {
        const estopped = r.mode === "estopped";
        return el(
          "tr",
          { "data-robot": r.robot_id, class: [r.live ? "" : "lost", estopped ? "estopped" : ""].join(" ") },
          el("td", { class: "rid" }, r.robot_id),
          el("td", {}, r.platform ? `${r.platform} · ${r.model}` : "–"),
          el("td", { class: "caps" }, r.capabilities.join(", ")),
          el("td", { class: "battery" }, r.battery_frac === null ? "–" : `${Math.round(100 * r.battery_frac)} %`),
          el("td", { class: `mode mode-${r.mode || "none"}` }, r.mode || "–"),
          el("td", { class: "pose" }, r.pose ? `${fmt(r.pose.x_m, 1)}, ${fmt(r.pose.y_m, 1)}` : "–"),
          el(
            "td",
            { class: "assignment" },
            r.assignment_version ? `v${r.assignment_version} · ${r.assigned_cells} cells` : "–",
          ),
          el(
            "td",
            { class: `status status-${r.status}` },
            r.status + (r.benched_s !== null ? ` (${Math.ceil(r.benched_s)} s)` : ""),
          ),
          el("td", { class: "task" }, r.task_state || "–"),
          el(
            "td",
            {},
            el("button", { type: "button", class: "estop small", "data-estop": "engage", "data-robot": r.robot_id }, "stop"),
            el("button", { type: "button", class: "release small", "data-estop": "release", "data-robot": r.robot_id }, "release"),
          ),
        );
      }),
    );
    if (!data.robots.length) tbody.append(el("tr", {}, el("td", { colSpan: 10, class: "empty" }, "no robot yet")));
    document.body.classList.toggle("estop-held", data.estop_all || data.estop_robots.length > 0);
  }

  // --- map -----------------------------------------------------------------------------------
  function bytes(b64) {
    const s = atob(b64);
    const a = new Uint8Array(s.length);
    for (let i = 0; i < s.length; i++) a[i] = s.charCodeAt(i);
    return a;
  }

  function hue(i) {
    return (205 + i * 137.508) % 360; // robot 0 blue; red stays for e-stops and victims
  }

  function drawMap(m, robots) {
    const canvas = $("map");
    const W = m.width, H = m.height;
    const box = Math.min(canvas.parentElement.clientWidth - 8, 720);
    const px = Math.max(1, Math.floor(Math.min(box / W, 480 / H)));
    canvas.width = W * px;
    canvas.height = H * px;
    const ctx = canvas.getContext("2d");
    const base = bytes(m.base), cov = bytes(m.covered), own = bytes(m.owner);
    for (let r = 0; r < H; r++) {
      for (let c = 0; c < W; c++) {
        const i = r * W + c;
        const b = base[i], o = own[i], cv = cov[i];
        let color;
        if (b === 0) color = "#2b2b2b";
        else if (b === 2) color = "#5a5a5a";
        else if (b === 3) color = "#8a3030";
        else if (o !== 255) color = cv ? `hsl(${hue(o)},55%,48%)` : `hsl(${hue(o)},60%,86%)`;
        else color = cv ? "#5f9f5f" : "#f2f2f2";
        ctx.fillStyle = color;
        ctx.fillRect(c * px, (H - 1 - r) * px, px, px); // row 0 is the south edge: draw north up
      }
    }
    const cs = m.cell_size_m;
    const toX = (x) => ((x - m.origin_x_m) / cs) * px;
    const toY = (y) => (H - (y - m.origin_y_m) / cs) * px;
    const mark = Math.max(5, px * 0.7);
    ctx.font = `${Math.max(10, Math.min(14, px))}px sans-serif`;
    for (const e of m.entities) {
      const x = toX(e.x_m), y = toY(e.y_m);
      const colors = { unconfirmed: "#e08a00", confirmed: "#d00000", dismissed: "#888888", rescued: "#00a040" };
      ctx.strokeStyle = ctx.fillStyle = colors[e.state] || "#000";
      ctx.lineWidth = 2;
      ctx.beginPath();
      if (e.kind === "victim") {
        ctx.moveTo(x - mark / 2, y - mark / 2); ctx.lineTo(x + mark / 2, y + mark / 2);
        ctx.moveTo(x + mark / 2, y - mark / 2); ctx.lineTo(x - mark / 2, y + mark / 2);
        ctx.stroke();
      } else {
        ctx.moveTo(x, y - mark / 2); ctx.lineTo(x + mark / 2, y + mark / 2); ctx.lineTo(x - mark / 2, y + mark / 2);
        ctx.closePath(); ctx.fill();
      }
      ctx.fillText(e.entity_id, x + mark / 2 + 2, y - 2);
    }
    for (const r of robots) {
      if (!r.pose) continue;
      const x = toX(r.pose.x_m), y = toY(r.pose.y_m);
      const o = m.owners.indexOf(r.robot_id);
      ctx.fillStyle = r.mode === "estopped" ? "#d00000" : o >= 0 ? `hsl(${hue(o)},70%,30%)` : "#222";
      ctx.strokeStyle = "#fff";
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      ctx.arc(x, y, Math.max(4, px * 0.45), 0, 2 * Math.PI);
      ctx.fill(); ctx.stroke();
      ctx.beginPath();
      ctx.strokeStyle = ctx.fillStyle;
      ctx.moveTo(x, y);
      ctx.lineTo(x + Math.cos(r.pose.yaw_rad) * px, y - Math.sin(r.pose.yaw_rad) * px);
      ctx.stroke();
      ctx.fillStyle = "#000";
      ctx.fillText(r.robot_id, x + 6, y + 14);
    }
    const pct = (100 * m.covered_fraction).toFixed(1);
    $("coverage-pct").textContent = `${pct} % (${m.covered_cells}/${m.searchable_cells} cells)`;
    $("coverage-bar").style.width = `${pct}%`;
    $("map-info").textContent =
      `${W}×${H} cells of ${cs} m` + (m.stride > 1 ? ` (every ${m.stride}th cell shown)` : "");
  }

  // --- registry ------------------------------------------------------------------------------
  const VERBS = { confirmed: "confirm", dismissed: "dismiss", rescued: "rescued", unconfirmed: "unconfirm" };

  function renderEntities(data) {
    const known = new Set(data.entities.map((e) => e.entity_id));
    for (const id of [...selected]) if (!known.has(id)) selected.delete(id);
    const tbody = $("entities").tBodies[0];
    tbody.replaceChildren(
      ...data.entities.map((e) => {
        const box = el("input", { type: "checkbox", checked: selected.has(e.entity_id), title: "select for merge" });
        box.addEventListener("change", () => {
          if (box.checked) selected.add(e.entity_id);
          else selected.delete(e.entity_id);
          $("merge").disabled = selected.size !== 2;
        });
        const details = el(
          "details",
          { open: openDetails.has(e.entity_id) },
          el("summary", {}, `${e.members.length}`),
          el(
            "ul",
            {},
            ...e.members.map((d) =>
              el(
                "li",
                {},
                d,
                e.members.length > 1
                  ? el("button", {
                      type: "button", class: "small",
                      onclick: () => act(`detach ${d}`, "/api/detach", { detection_id: d }),
                    }, "detach")
                  : null,
              ),
            ),
          ),
        );
        details.addEventListener("toggle", () => {
          if (details.open) openDetails.add(e.entity_id);
          else openDetails.delete(e.entity_id);
        });
        return el(
          "tr",
          { "data-entity": e.entity_id, class: `state-${e.state}` },
          el("td", {}, box),
          el("td", { class: "eid" }, e.entity_id),
          el("td", {}, e.kind),
          el("td", { class: "state" }, e.state),
          el("td", {}, `${fmt(e.x_m, 1)}, ${fmt(e.y_m, 1)}, ${fmt(e.z_m, 1)}`),
          el("td", {}, fmt(e.sigma_m, 2)),
          el("td", {}, details),
          el("td", {}, e.robots.join(", ")),
          el("td", {}, fmt(e.confidence, 2)),
          el(
            "td",
            { class: "actions" },
            ...e.next_states.map((s) =>
              el("button", {
                type: "button", class: `small act-${s}`, "data-action": s,
                onclick: () => act(`${e.entity_id} → ${s}`, `/api/entities/${encodeURIComponent(e.entity_id)}/state`, { state: s }),
              }, VERBS[s] || s),
            ),
          ),
        );
      }),
    );
    if (!data.entities.length) tbody.append(el("tr", {}, el("td", { colSpan: 10, class: "empty" }, "none reported yet")));
    $("merge").disabled = selected.size !== 2;
    const mbody = $("merges").tBodies[0];
    mbody.replaceChildren(
      ...data.merges.map((m) =>
        el(
          "tr",
          { "data-merge": m.merge_id, class: m.undone ? "undone" : "" },
          el("td", {}, m.merge_id),
          el("td", {}, m.kept),
          el("td", {}, m.absorbed),
          el("td", {}, m.by),
          el("td", {}, m.undone ? "undone" : el("button", {
            type: "button", class: "small",
            onclick: () => act(`unmerge ${m.merge_id}`, `/api/merges/${encodeURIComponent(m.merge_id)}/unmerge`, {}),
          }, "unmerge")),
        ),
      ),
    );
  }

  function renderLog(data) {
    const t = (ms) => new Date(ms).toLocaleTimeString();
    $("actions").replaceChildren(
      ...data.operator_actions.map((a) => el("li", {}, `${t(a.stamp_ms)} ${a.operator}: ${a.action} ${JSON.stringify(a.args)}`)),
    );
    $("events").replaceChildren(
      ...data.events.map((e) => el("li", { class: `lvl-${e.level}` }, `${t(e.stamp_ms)} [${e.source}] ${e.message}`)),
    );
  }

  // --- polling -------------------------------------------------------------------------------
  let busy = false;
  let tick = 0;
  async function refresh() {
    if (busy) return;
    busy = true;
    try {
      const [fleet, map, ents] = await Promise.all([get("/api/fleet"), get("/api/map"), get("/api/entities")]);
      renderFleet(fleet);
      lastMap = map;
      drawMap(map, fleet.robots);
      renderEntities(ents);
      if (tick++ % 3 === 0) {
        const [log, stats] = await Promise.all([get("/api/events"), get("/api/stats")]);
        renderLog(log);
        $("stats").textContent = JSON.stringify(stats, null, 1);
      }
      document.body.classList.remove("stale");
    } catch (e) {
      document.body.classList.add("stale");
      say(`cannot update: ${e.message}`, true);
    } finally {
      busy = false;
    }
  }

  $("replan").addEventListener("click", () => act("re-plan", "/api/replan", {}));
  $("merge").addEventListener("click", () => {
    const [kept, absorbed] = [...selected];
    selected.clear();
    act(`merge ${absorbed} into ${kept}`, "/api/merge", { kept, absorbed });
  });
  $("logout-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    await post("/api/logout", {}).catch(() => null);
    location.assign("/login");
  });
  document.addEventListener("sarmesh-estop", () => refresh());
  window.addEventListener("resize", () => lastMap && drawMap(lastMap, lastFleet));
  refresh();
  setInterval(refresh, 1000);
})();
