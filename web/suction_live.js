// A live drain run's status (what it measured removed, its newest decisions, why it ended), and
// after a suction run: its summary (removed fraction, time, volume, immersion), and the re-plan
// the server proposes when the measured blood departs from the plan (accept / ignore); while
// continuous suction re-plans on its own, its count instead of the proposal. Mounted
// by live_endoscope.js under the live view and fed its status poll (GET /api/endoscope/status);
// requests go through the api() it passes in (token and the page's control lease).

function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  Object.entries(attrs).forEach(([k, v]) => e.setAttribute(k, v));
  if (text) e.textContent = text;
  return e;
}

const pct = (f) => (f == null ? "—" : `${(100 * f).toFixed(1)} %`);
const num = (v, d = 1, unit = "") => (v == null ? "—" : `${Number(v).toFixed(d)}${unit}`);

export function summaryRows(s) {
  return [
    ["outcome", s.reason && s.reason.startsWith(s.status) ? s.reason : `${s.status}${s.reason ? `: ${s.reason}` : ""}`],
    ["run time", num(s.time_s, 1, " s")],
    ["blood removed (measured)", pct(s.removed_fraction)],
    ["time to clear (≥ 98 %)", s.time_to_clear_s == null ? "not reached" : num(s.time_to_clear_s, 1, " s")],
    ["area at start → end", `${num(s.initial_area_mm2, 0)} → ${num(s.final_area_mm2, 0)} mm²`],
    ["volume removed (est.)", num(s.removed_volume_ml, 2, " mL")],
    ["pump drew", `${num(s.aspirated_ml, 2, " mL")} in ${num(s.pump_on_s, 1, " s")}`],
    ["immersion (est.)", pct(s.immersion_fraction)],
    ["air exposure (est.)", num(s.air_exposure_s, 1, " s")],
  ];
}

export function mountSuctionLive(root, api) {
  const summary = el("div", { id: "suction-summary", hidden: "" });
  const proposal = el("div", { id: "replan-proposal", class: "row wrap", role: "alert", hidden: "" });
  // the accepted re-plan's progress and its start button: apart from the proposal, which a newer
  // proposal from the server replaces at any poll
  const flow = el("div", { id: "replan-flow", class: "row wrap", hidden: "" });
  const cont = el("div", { id: "continuous-status", class: "muted", "aria-live": "polite", hidden: "" });
  const live = el("div", { id: "live-suction", hidden: "" });
  root.append(live, summary, cont, proposal, flow);
  const dismissed = new Set();
  let shownFor = null, asking = false, current = null;

  function renderSummary(s) {
    const table = el("table", { class: "mono" });
    summaryRows(s).forEach(([k, v]) => { const tr = el("tr"); tr.append(el("th", {}, k), el("td", {}, v)); table.append(tr); });
    summary.replaceChildren(el("h4", {}, `Suction run ${s.run_id}: summary`), table);
    summary.hidden = false;
  }

  async function accept(p) {
    const say = (t) => { flow.replaceChildren(el("span", { id: "replan-status" }, t)); flow.hidden = false; };
    proposal.hidden = true;
    try {
      say("capturing the field…");
      const cap = await api("/api/suction/capture", { method: "POST", body: "{}" });
      say("planning on the blood left…");
      const plan = await api("/api/suction/plan", { method: "POST",
        body: JSON.stringify({ image_id: cap.image_id, seed_px: p.seed_px }) });
      const start = el("button", { class: "btn", id: "replan-start" }, "Start suction");
      start.onclick = async () => {
        try {
          const r = await api("/api/suction/start", { method: "POST", body: JSON.stringify({ plan_id: plan.plan_id, origin: "browser" }) });
          say(`suction run ${r.run_id} started on the new plan`);
        } catch (e) { say(`start refused: ${e.message}`); }
      };
      const est = plan.est_time_s == null ? "" : `, about ${plan.est_time_s.toFixed(0)} s`;
      flow.replaceChildren(el("span", { id: "replan-status" },
        `new plan ${plan.plan_id} on the live view (${(plan.area_mm2 || 0).toFixed(0)} mm²${est}) `), start);
    } catch (e) { say(`re-plan failed: ${e.message}`); }
  }

  function renderProposal(p) {
    if (!p || dismissed.has(p.id)) {
      if (current && (!p || current !== p.id)) proposal.hidden = true;
      return;
    }
    if (current === p.id) { const r = proposal.querySelector("#replan-reason"); if (r) r.textContent = `Field changed: ${p.reason}.`; return; }
    current = p.id;
    const yes = el("button", { class: "btn", id: "replan-accept" }, "Re-plan");
    const no = el("button", { class: "btn subtle", id: "replan-ignore" }, "Ignore");
    yes.onclick = () => { dismissed.add(p.id); proposal.hidden = true; accept(p); };
    no.onclick = () => { dismissed.add(p.id); proposal.hidden = true; };
    proposal.replaceChildren(el("span", { id: "replan-reason" }, `Field changed: ${p.reason}.`), yes, no);
    proposal.hidden = false;
  }

  // a live drain run: what it measures and decides, while it runs and after it ended
  function renderLive(l, m, active) {
    live.hidden = !l;
    if (!l) return;
    const removed = m && m.remaining_fraction != null ? Math.max(0, 1 - m.remaining_fraction) : null;
    const state = l.active ? (active ? "draining" : "starting") : l.cleared ? "ended, field measured clear" : `ended: ${l.ended}`;
    const head = el("p", { id: "live-suction-status", class: "mono" },
      `live drain ${l.run_id} · ${state} · blood removed ${pct(removed)}` +
      (m ? ` · ${num(m.area_mm2, 0, " mm²")} left` : "") + ` · ${l.decisions} decision${l.decisions === 1 ? "" : "s"}`);
    const bar = el("progress", { id: "live-suction-removed", max: "1", "aria-label": "blood removed (measured)" });
    bar.value = removed == null ? 0 : removed;
    const list = el("ol", { id: "live-suction-decisions", class: "mono decisions" });
    for (const d of l.recent || []) {
      list.append(el("li", { value: String(d.n) }, `${num(d.t_run_s, 1, " s")} ${d.kind}: ${d.message}`));
    }
    live.replaceChildren(head, bar, list);
  }

  return {
    update(status) {
      renderLive(status.live, status.measurement, status.run_active && status.live && status.live.run_id === status.run_id);
      const c = status.continuous;
      cont.hidden = !c;
      if (c) cont.textContent = c.active ? `continuous: ${c.replans} re-plan${c.replans === 1 ? "" : "s"} (${c.phase})`
        : `continuous ended after ${c.replans} re-plan${c.replans === 1 ? "" : "s"}: ${c.ended}`;
      renderProposal(c && c.active ? null : status.replan);  // the server re-plans itself meanwhile
      const rid = status.run_id;
      if (rid && status.run_active) { summary.hidden = true; shownFor = null; return; }
      if (!rid || rid === shownFor || asking) return;
      asking = true;
      api(`/api/suction/summary/${encodeURIComponent(rid)}`).then((s) => { shownFor = rid; renderSummary(s); })
        .catch(() => {}).finally(() => { asking = false; });
    },
  };
}
