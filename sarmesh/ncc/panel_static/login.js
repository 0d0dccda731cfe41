"use strict";
// Logs in through the JSON API so a wrong password shows inline; without this file the form posts itself.
(function () {
  const form = document.getElementById("login-form");
  const err = document.getElementById("login-error");
  if (new URLSearchParams(location.search).get("failed")) {
    err.textContent = "Wrong name or password.";
  }
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    err.textContent = "";
    const body = {
      name: document.getElementById("login-name").value,
      password: document.getElementById("login-password").value,
    };
    try {
      const r = await fetch("/api/login", {
        method: "POST",
        credentials: "same-origin",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify(body),
      });
      if (r.ok) {
        location.assign("/");
        return;
      }
      const data = await r.json().catch(() => ({}));
      err.textContent = data.error || `login failed (HTTP ${r.status})`;
    } catch (e) {
      err.textContent = `cannot reach the NCC: ${e}`;
    }
  });
})();
