"""Continuous suction on the page: the Start suction checkbox, and the live view's "continuous: N
re-plans" line in place of the re-plan proposal while the server re-plans by itself."""

from __future__ import annotations

from web_fixtures import VIEWPORT, browser, console  # noqa: F401 (fixtures)


def test_the_continuous_checkbox_and_the_replan_count_replace_the_proposal(browser, console):
    ctx = browser.new_context(viewport=VIEWPORT)
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(console.url, wait_until="domcontentloaded")
    box = page.locator("#suction-continuous")
    assert box.get_attribute("type") == "checkbox" and not box.is_checked()
    label = page.locator("label:has(#suction-continuous)")
    assert label.inner_text().strip() == "keep watching"  # live drain, the default strategy
    assert "drain new bleeding until the time limit" in label.get_attribute("title")
    page.select_option("#suction-strategy", "path")
    assert label.inner_text().strip() == "continuous"
    assert "re-plan on the live view and go on until the field is clear" in label.get_attribute("title")
    r = page.evaluate("""async () => {
      const { mountSuctionLive } = await import("/static/suction_live.js");
      const root = document.createElement("div");
      document.body.append(root);
      const live = mountSuctionLive(root, async () => { throw new Error("no request expected"); });
      const replan = { id: "r7", reason: "the run ended with 40 % of the blood left", seed_px: [10, 20] };
      const cont = { active: true, replans: 2, max_replans: 20, phase: "planning", runs: ["r1", "r2", "r3"] };
      const shown = () => ({ text: root.querySelector("#continuous-status").textContent,
        contHidden: root.querySelector("#continuous-status").hidden,
        proposalHidden: root.querySelector("#replan-proposal").hidden });
      live.update({ run_id: "r3", run_active: true, replan, continuous: cont });
      const active = shown();
      live.update({ run_id: "r3", run_active: true, replan,
        continuous: { ...cont, active: false, phase: "ended", ended: "abort requested" } });
      const ended = shown();
      live.update({ run_id: "r3", run_active: true, replan: null, continuous: null });
      const none = shown();
      root.remove();
      return { active, ended, none };
    }""")
    assert r["active"] == {"text": "continuous: 2 re-plans (planning)", "contHidden": False, "proposalHidden": True}
    assert r["ended"]["text"] == "continuous ended after 2 re-plans: abort requested"
    assert r["ended"]["proposalHidden"] is False  # the operator decides again once it has ended
    assert r["none"]["contHidden"] is True
    assert not errors, errors
    ctx.close()
