// The viser 3-D scene in an <iframe> (mixed into the Console).
const $ = (id) => document.getElementById(id);

/** Fallback camera (metres, viser's z-up world; the RCM at the origin, the work plane 0.17 m below). */
export const SCENE_VIEW = {
  initialCameraPosition: "0.134,-0.18,-0.016",
  initialCameraLookAt: "0,0,-0.1",
  initialCameraUp: "0,0,1",
  hideViserLogo: "1",
};

export const sceneMethods = {
  setScene(url) {
    const msg = $("scene-msg");
    if (!url) {
      if (this.status && "viser_url" in this.status) msg.textContent = "The 3-D scene is not running on this server (started without viser).";
      return;
    }
    if (this.sceneUrl === url) return;
    this.sceneUrl = url;
    this.showScene($("scene-on").checked);
  },

  /** Load or unload the viser iframe (unloading stops its software-WebGL rendering). */
  showScene(on) {
    const frame = $("scene"), msg = $("scene-msg");
    const url = this.sceneUrl;
    if (!on) {
      frame.removeAttribute("src");
      frame.hidden = true;
      msg.hidden = false;
      msg.textContent = "3-D view is off (tick \"show\" to load it).";
      return;
    }
    frame.hidden = false;
    if (!url) return;
    const u = new URL(url, window.location.href);
    // Load the scene from a different *site* than this page (127.0.0.1 <-> localhost are the
    // same machine): Chromium then renders it in its own process, so the scene's heavy
    // start-up and WebGL never stall this page's heartbeat, charts or ABORT key.
    const here = window.location.hostname;
    if (u.hostname === here && (here === "127.0.0.1" || here === "localhost")) {
      u.hostname = here === "127.0.0.1" ? "localhost" : "127.0.0.1";
    }
    // Frame the robot and the work plane (the server's URL normally carries this already; see
    // server/scene.py SCENE_VIEW). viser's panel and notices sit outside the visible box (style.css).
    if (!u.searchParams.has("initialCameraPosition")) {
      for (const [k, v] of Object.entries(SCENE_VIEW)) u.searchParams.set(k, v);
    }
    frame.src = u.toString();
    frame.addEventListener("load", () => { msg.hidden = true; }, { once: true });
    msg.textContent = `Loading the 3-D scene from ${url} …`;
  },
};
