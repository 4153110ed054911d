// BREATH-VL live viewer: the session list and one session's live page.
// Hand-written, no library (hospital networks are offline). Text goes in with
// textContent only, never innerHTML.
"use strict";

(function () {
  const $ = (id) => document.getElementById(id);
  const DASH = "\u2013";

  function fmt(x, digits) {
    return (x === null || x === undefined || Number.isNaN(Number(x))) ? DASH : Number(x).toFixed(digits);
  }

  async function getJSON(url) {
    const r = await fetch(url, { credentials: "same-origin", cache: "no-store" });
    if (r.status === 401) { window.location.assign("/viewer/login"); throw new Error("logged out"); }
    let body = null;
    try { body = await r.json(); } catch (e) { body = null; }
    if (!r.ok) { throw new Error((body && body.detail) || ("HTTP " + r.status)); }
    return body;
  }

  // ---- the session list ----
  function listPage() {
    const tbody = document.querySelector("#sessions tbody");
    function cell(tr, text, cls) {
      const td = document.createElement("td");
      td.textContent = text;
      if (cls) { td.className = cls; }
      tr.appendChild(td);
      return td;
    }
    async function refresh() {
      try {
        const body = await getJSON("/viewer/api/sessions");
        tbody.replaceChildren();
        for (const s of body.sessions) {
          const tr = document.createElement("tr");
          tr.dataset.session = s.session_id;
          const a = document.createElement("a");
          a.href = "/viewer/sessions/" + encodeURIComponent(s.session_id);
          a.textContent = s.session_id.slice(0, 12);
          cell(tr, "").appendChild(a);
          cell(tr, s.patient_id);
          cell(tr, s.patient_tag);
          cell(tr, s.method);
          cell(tr, s.state);
          cell(tr, String(s.frames_tracked), "num frames-tracked");
          cell(tr, fmt(s.fps, 1), "num");
          cell(tr, (s.last && s.last.branch) || DASH);
          tbody.appendChild(tr);
        }
        $("no-sessions").hidden = body.sessions.length > 0;
        $("list-error").textContent = "";
      } catch (e) {
        $("list-error").textContent = "cannot list the sessions: " + e.message;
      }
    }
    refresh();
    setInterval(refresh, 2000);
  }

  // ---- one session ----
  function Projections(branches, orientation) {
    // views in the patient's frame: an LPS map is shown as RAS; the coronal view
    // has the patient's right on the left (facing the patient), the sagittal view
    // has anterior to the right; superior up in both
    const flip = orientation === "LPS" ? [-1, -1, 1] : [1, 1, 1];
    const views = {
      coronal: (p) => [-p[0] * flip[0], -p[2] * flip[2]],
      sagittal: (p) => [p[1] * flip[1], -p[2] * flip[2]],
    };
    const fits = {};
    for (const name of Object.keys(views)) {
      const canvas = $(name);
      let lo = [Infinity, Infinity], hi = [-Infinity, -Infinity];
      for (const b of branches) {
        for (const p of b.points) {
          const q = views[name](p);
          lo = [Math.min(lo[0], q[0]), Math.min(lo[1], q[1])];
          hi = [Math.max(hi[0], q[0]), Math.max(hi[1], q[1])];
        }
      }
      const m = 16;
      const s = Math.min((canvas.width - 2 * m) / Math.max(hi[0] - lo[0], 1e-6),
                         (canvas.height - 2 * m) / Math.max(hi[1] - lo[1], 1e-6));
      const ox = (canvas.width - s * (hi[0] - lo[0])) / 2, oy = (canvas.height - s * (hi[1] - lo[1])) / 2;
      fits[name] = { canvas: canvas, f: (p) => { const q = views[name](p); return [ox + s * (q[0] - lo[0]), oy + s * (q[1] - lo[1])]; } };
    }
    this.draw = function (path, pose) {
      for (const name of Object.keys(fits)) {
        const { canvas, f } = fits[name];
        const g = canvas.getContext("2d");
        g.fillStyle = "#0b0d10";
        g.fillRect(0, 0, canvas.width, canvas.height);
        g.lineCap = "round";
        for (const b of branches) {
          g.strokeStyle = (pose && b.name === pose.branch) ? "#4fc3f7" : "#5d6b7a";
          g.lineWidth = b.parent === null ? 4 : 2;
          g.beginPath();
          b.points.forEach((p, i) => { const q = f(p); if (i) { g.lineTo(q[0], q[1]); } else { g.moveTo(q[0], q[1]); } });
          g.stroke();
        }
        if (path.length > 1) {
          g.strokeStyle = "#ffb74d";
          g.lineWidth = 1.5;
          g.beginPath();
          path.forEach((p, i) => { const q = f(p); if (i) { g.lineTo(q[0], q[1]); } else { g.moveTo(q[0], q[1]); } });
          g.stroke();
        }
        if (pose) {
          const c = f(pose.position);
          const r = pose.rotation;  // camera-to-map, row-major: column 2 is the optical axis
          if (r && r.length === 9) {
            const tip = f([pose.position[0] + 6 * r[2], pose.position[1] + 6 * r[5], pose.position[2] + 6 * r[8]]);
            g.strokeStyle = "#ff5252";
            g.lineWidth = 2;
            g.beginPath(); g.moveTo(c[0], c[1]); g.lineTo(tip[0], tip[1]); g.stroke();
          }
          g.fillStyle = "#ff5252";
          g.beginPath(); g.arc(c[0], c[1], 4, 0, 2 * Math.PI); g.fill();
        }
      }
    };
  }

  function sessionPage() {
    const id = decodeURIComponent(window.location.pathname.split("/").filter(Boolean).pop());
    const base = "/viewer/api/sessions/" + encodeURIComponent(id);
    const path = [];
    let pose = null, maps = null, drawQueued = false;

    function redraw() {
      if (!maps || drawQueued) { return; }
      drawQueued = true;
      window.requestAnimationFrame(() => { drawQueued = false; maps.draw(path, pose); });
    }
    function counters(ev) {
      if (ev.frames_tracked !== undefined) { $("frames-tracked").textContent = String(ev.frames_tracked); }
    }
    function showPose(ev) {
      pose = ev;
      $("frame-index").textContent = String(ev.frame);
      $("branch").textContent = ev.branch || DASH;
      $("insertion-depth").textContent = fmt(ev.insertion_depth, 2);
      $("tracking-state").textContent = ev.tracking_state || (ev.status || DASH);
      $("confidence").textContent = fmt(ev.confidence, 2);
      const lat = ev.latency_ms || {};
      $("latency").textContent = lat.gateway === undefined ? DASH : fmt(lat.gateway, 1) + " ms";
      $("latency-detail").textContent = "latency per stage: " + Object.keys(lat).map((k) => k + " " + fmt(lat[k], 1) + " ms").join(", ");
      $("fps").textContent = fmt(ev.fps, 1);
      counters(ev);
      redraw();
    }

    getJSON(base + "/map").then((m) => { maps = new Projections(m.branches, m.orientation); redraw(); })
      .catch((e) => { $("stream-error").textContent = "cannot load the airway map: " + e.message; });

    const es = new EventSource(base + "/events");
    es.addEventListener("state", (msg) => {
      const s = JSON.parse(msg.data);
      $("session-id").textContent = s.session_id;
      $("patient").textContent = s.patient_id + " (" + s.patient_tag + ")";
      $("method").textContent = s.method;
      $("state").textContent = s.state;
      path.length = 0;
      for (const p of (s.path || [])) { path.push(p); }
      counters(s);
      if (s.last) { showPose(s.last); }
      redraw();
    });
    es.addEventListener("pose", (msg) => {
      const ev = JSON.parse(msg.data);
      $("state").textContent = "tracking";
      path.push(ev.position);
      if (path.length > 600) { path.shift(); }
      showPose(ev);
      if (ev.jpeg) {
        $("frame").src = "data:image/jpeg;base64," + ev.jpeg;
        $("frame-at").textContent = String(ev.frame);
      }
    });
    es.addEventListener("view", (msg) => {
      const v = JSON.parse(msg.data);
      $("view").src = "data:image/jpeg;base64," + v.jpeg;
      $("view-at").textContent = String(v.frame);
    });
    es.addEventListener("closed", (msg) => {
      const ev = JSON.parse(msg.data);
      es.close();
      $("state").textContent = "closed";
      $("fps").textContent = fmt(0, 1);
      counters(ev);
    });
    es.onerror = () => {
      $("stream-error").textContent = es.readyState === EventSource.CLOSED
        ? "the event stream closed" : "the event stream is reconnecting\u2026";
    };
    es.onopen = () => { $("stream-error").textContent = ""; };
  }

  const page = document.body.dataset.page;
  if (page === "list") { listPage(); } else if (page === "session") { sessionPage(); }
})();
