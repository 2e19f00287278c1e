// SeeTree pages: the pairing token, JSON requests and messages. No framework, no network but the appliance.
"use strict";
const seetree = (() => {
  const KEY = "seetree-token";
  function token() { return localStorage.getItem(KEY) || ""; }
  function setToken(t) { if (t) localStorage.setItem(KEY, t.trim()); else localStorage.removeItem(KEY); }
  // GET (body undefined) or POST JSON; resolves to the parsed JSON, rejects with an Error whose
  // message is the server's (the API answers errors as {"error": "..."}).
  async function api(path, body) {
    const opts = { headers: {} };
    if (body !== undefined) {
      opts.method = "POST";
      opts.headers["Content-Type"] = "application/json";
      opts.body = JSON.stringify(body);
    }
    if (token()) opts.headers["X-SeeTree-Token"] = token();
    const res = await fetch(path, opts);
    let data = null;
    try { data = await res.json(); } catch (e) { data = null; }
    if (!res.ok) {
      const err = new Error((data && (data.error || data.message)) || `${res.status} ${res.statusText}`);
      err.status = res.status;
      throw err;
    }
    return data;
  }
  function say(el, text, kind) {
    el.textContent = text;
    el.className = "message" + (kind ? " " + kind : "");
  }
  // The token field every page with controls shows: stored in the browser, sent with every control.
  function tokenField(input, button, messageEl) {
    input.value = token();
    button.addEventListener("click", async () => {
      setToken(input.value);
      try {
        await api("/api/auth/check", {});
        say(messageEl, "paired: controls enabled", "done");
      } catch (e) {
        say(messageEl, e.message, "error");
      }
    });
  }
  return { api, token, setToken, say, tokenField };
})();
