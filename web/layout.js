// Layout helpers: the 3-D scene as the main view (maximise / restore, reset the camera), the
// header's height as a CSS variable (the maximised scene sits right under it), and the
// workflow panels' main actions kept in view (sticky action bars, see style.css).
const $ = (id) => document.getElementById(id);

export function initLayout(app) {
  // The maximised scene starts where the panels start: under the header and any banner.
  const main = $("main");
  const setTop = () => document.documentElement.style.setProperty("--main-top", `${Math.round(main.getBoundingClientRect().top)}px`);
  setTop();
  if (typeof ResizeObserver !== "undefined") {
    const ro = new ResizeObserver(setTop);
    for (const el of [document.querySelector("header.top"), $("conn-banner"), $("fault"), $("banner-box")]) if (el) ro.observe(el);
  }
  window.addEventListener("resize", setTop);

  const btn = $("btn-scene-max");
  const apply = (on) => {
    document.body.toggleAttribute("data-scene-max", on);
    btn.setAttribute("aria-pressed", String(on));
    btn.textContent = on ? "Restore layout" : "Maximise";
    btn.title = on ? "Back to the panels (the state, ABORT and the live error stay in the header)" :
      "Make the 3-D scene the main view (the header with state, ABORT and the live error stays visible)";
    localStorage.setItem("vertip.sceneMax", on ? "1" : "0");
  };
  btn.addEventListener("click", () => apply(!document.body.hasAttribute("data-scene-max")));
  apply(localStorage.getItem("vertip.sceneMax") === "1");
  app.maximiseScene = apply;

  $("btn-scene-reset").addEventListener("click", () => {
    // viser applies the initial camera from its URL on load: reloading the frame re-frames the robot
    const f = $("scene");
    if (f.src) f.src = f.src;
  });
}
