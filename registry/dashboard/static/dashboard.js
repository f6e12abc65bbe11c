/* CORAL Registry dashboard: progressive enhancement only.
 *
 * Every page is complete without this file (server-rendered numbers, SVG
 * charts, plain links and GET forms). With it:
 *   - live refresh: poll a cheap change token, and when it moves, fetch the
 *     same URL again and swap the regions marked [data-live-region];
 *   - chart tooltips (pointer and keyboard);
 *   - the what-if control answers as you type or drag, and draws its line;
 *   - the experts table sorts, filters and pages without a full reload;
 *   - copy buttons.
 * No external requests: everything goes to this server's own origin.
 */
(function () {
  "use strict";

  var doc = document;
  var body = doc.body;
  doc.documentElement.classList.add("js");

  function $(sel, root) { return (root || doc).querySelector(sel); }
  function $all(sel, root) { return Array.prototype.slice.call((root || doc).querySelectorAll(sel)); }
  function debounce(fn, ms) {
    var t = null;
    return function () {
      var args = arguments, self = this;
      clearTimeout(t);
      t = setTimeout(function () { fn.apply(self, args); }, ms);
    };
  }
  function fmtSize(n) {
    var units = ["B", "kB", "MB", "GB", "TB"], v = n;
    for (var i = 0; i < units.length; i++) {
      if (Math.abs(v) < 1000 || i === units.length - 1) {
        return i === 0 ? Math.trunc(v) + " B" : v.toFixed(1) + " " + units[i];
      }
      v /= 1000;
    }
    return String(n);
  }
  function compactSize(n) { return fmtSize(n).replace(".0 ", " "); }
  function budgetText(n) { return fmtSize(n).replace(".0 ", " ").replace(" ", "").replace("kB", "KB"); }
  function parseHTML(text) { return new DOMParser().parseFromString(text, "text/html"); }
  function nowText() { return new Date().toISOString().slice(11, 19); }
  function setStatus(text) {
    var el = $("[data-live-status]");
    if (el) { el.textContent = text; }
  }

  /* ------------------------------------------------------------------ live refresh */
  var live = {
    token: body.getAttribute("data-change-token") || "",
    url: body.getAttribute("data-changes-url") || "",
    ms: Math.max(250, parseInt(body.getAttribute("data-poll-ms") || "5000", 10) || 5000),
    busy: false,
    timer: null
  };

  // What to highlight after a refresh: rows and figures that are new or changed, not whole regions.
  function snapshot(el) {
    var seen = {};
    $all("tr[data-expert-id], [data-stat]", el).forEach(function (n) {
      var key = n.hasAttribute("data-stat") ? "s:" + n.getAttribute("data-stat") : "r:" + n.getAttribute("data-expert-id");
      seen[key] = n.hasAttribute("data-stat") ? n.getAttribute("data-value") : n.innerHTML;
    });
    return seen;
  }
  function flashChanges(el, before) {
    $all("tr[data-expert-id], [data-stat]", el).forEach(function (n) {
      var stat = n.hasAttribute("data-stat");
      var key = stat ? "s:" + n.getAttribute("data-stat") : "r:" + n.getAttribute("data-expert-id");
      var now = stat ? n.getAttribute("data-value") : n.innerHTML;
      if (before[key] !== now) { n.classList.add("flash"); }
    });
  }

  function swapRegions(fresh) {
    var changed = 0;
    $all("[data-live-region][id]").forEach(function (el) {
      var next = fresh.getElementById(el.id);
      if (next && next.innerHTML !== el.innerHTML) {
        var before = snapshot(el);
        el.innerHTML = next.innerHTML;
        flashChanges(el, before);
        changed++;
      }
    });
    var t = fresh.body && fresh.body.getAttribute("data-change-token");
    if (t) { live.token = t; body.setAttribute("data-change-token", t); }
    return changed;
  }

  function refreshPage() {
    return fetch(location.href, { headers: { "Accept": "text/html" }, cache: "no-store", credentials: "same-origin" })
      .then(function (r) { if (!r.ok) { throw new Error("HTTP " + r.status); } return r.text(); })
      .then(function (html) {
        var n = swapRegions(parseHTML(html));
        setStatus("Updated " + nowText() + " UTC" + (n ? "" : " · no visible change"));
        body.dispatchEvent(new CustomEvent("coral:refreshed", { detail: { regions: n } }));
        rerunWhatIfs();
      });
  }

  function poll() {
    live.timer = null;
    if (doc.hidden || live.busy || !live.url) { schedule(); return; }
    live.busy = true;
    fetch(live.url, { headers: { "Accept": "application/json" }, cache: "no-store", credentials: "same-origin" })
      .then(function (r) { return r.ok ? r.json() : null; })
      .then(function (data) {
        if (data && data.token && data.token !== live.token) {
          live.token = data.token;
          return refreshPage();
        }
        return null;
      })
      .catch(function () { setStatus("Registry unreachable; retrying"); })
      .then(function () { live.busy = false; schedule(); });
  }
  function schedule() {
    if (!live.timer) { live.timer = setTimeout(poll, live.ms); }
  }
  if (live.url) {
    body.classList.add("js-live");
    schedule();
    doc.addEventListener("visibilitychange", function () { if (!doc.hidden && !live.busy) { clearTimeout(live.timer); live.timer = null; poll(); } });
  }

  /* ------------------------------------------------------------------ chart tooltips */
  function tooltipFor(fig) {
    var tip = $(".tooltip", fig);
    if (!tip) {
      tip = doc.createElement("div");
      tip.className = "tooltip";
      tip.setAttribute("role", "status");
      tip.hidden = true;
      tip.appendChild(doc.createElement("strong"));
      tip.appendChild(doc.createElement("span"));
      fig.appendChild(tip);
    }
    return tip;
  }
  function showTip(pt) {
    var fig = pt.closest(".chart");
    if (!fig) { return; }
    var title = pt.querySelector("title");
    if (title) {
      // Our tooltip replaces the native one; the text stays on the element.
      pt.setAttribute("data-tip", title.textContent);
      pt.removeChild(title);
    }
    var parts = (pt.getAttribute("data-tip") || "").split(" — ");
    $all(".point.active", fig).forEach(function (p) { p.classList.remove("active"); });
    pt.classList.add("active");
    var tip = tooltipFor(fig);
    tip.firstChild.textContent = parts[0] || "";
    tip.lastChild.textContent = parts.slice(1).join(" — ");
    var fr = fig.getBoundingClientRect(), pr = pt.getBoundingClientRect();
    var x = pr.left + pr.width / 2 - fr.left;
    var half = Math.min(160, fr.width / 2);
    tip.style.left = Math.max(half, Math.min(fr.width - half, x)) + "px";
    tip.style.top = (pr.top - fr.top) + "px";
    tip.hidden = false;
  }
  function hideTip(fig) {
    var tip = fig && $(".tooltip", fig);
    if (tip) { tip.hidden = true; }
    if (fig) { $all(".point.active", fig).forEach(function (p) { p.classList.remove("active"); }); }
  }
  doc.addEventListener("pointerover", function (ev) {
    var pt = ev.target.closest && ev.target.closest("circle.point");
    if (pt) { showTip(pt); }
  });
  doc.addEventListener("pointerout", function (ev) {
    var pt = ev.target.closest && ev.target.closest("circle.point");
    if (pt) { hideTip(pt.closest(".chart")); }
  });
  doc.addEventListener("keydown", function (ev) {
    var svg = ev.target.closest && ev.target.closest(".chart-svg");
    if (!svg) { return; }
    var pts = $all("circle.point", svg);
    if (!pts.length) { return; }
    var cur = pts.indexOf($(".point.active", svg));
    if (ev.key === "ArrowRight" || ev.key === "ArrowLeft") {
      ev.preventDefault();
      var next = cur < 0 ? (ev.key === "ArrowRight" ? 0 : pts.length - 1) : Math.max(0, Math.min(pts.length - 1, cur + (ev.key === "ArrowRight" ? 1 : -1)));
      showTip(pts[next]);
    } else if (ev.key === "Escape") {
      hideTip(svg.closest(".chart"));
    }
  });
  doc.addEventListener("focusout", function (ev) {
    var svg = ev.target.closest && ev.target.closest(".chart-svg");
    if (svg) { hideTip(svg.closest(".chart")); }
  });

  /* ------------------------------------------------------------------ what-if */
  function drawWhatIf(form, bytes) {
    var svg = doc.getElementById(form.getAttribute("data-chart"));
    var g = svg && $("[data-ref='whatif']", svg);
    if (!g) { return; }
    var budget = $("[data-ref='budget']", svg);
    // At the budget in force the what-if line would only hide the budget line.
    if (!bytes || (budget && parseInt(budget.getAttribute("data-value"), 10) === bytes)) {
      g.setAttribute("display", "none");
      g.setAttribute("data-value", String(bytes || ""));
      return;
    }
    var yMax = parseFloat(svg.getAttribute("data-y-max"));
    var top = parseFloat(svg.getAttribute("data-plot-top"));
    var bottom = parseFloat(svg.getAttribute("data-plot-bottom"));
    var above = bytes > yMax;
    var y = above ? top : bottom - (bytes / yMax) * (bottom - top);
    var line = $("line", g), text = $("text", g);
    line.setAttribute("y1", y.toFixed(1));
    line.setAttribute("y2", y.toFixed(1));
    text.setAttribute("y", (y - 6).toFixed(1));
    text.textContent = "What-if " + compactSize(bytes) + (above ? " ↑ above scale" : "");
    g.setAttribute("data-value", String(bytes));
    g.removeAttribute("display");
  }

  function runWhatIf(form) {
    var input = $("input[name='whatif']", form);
    var out = form.parentNode.querySelector("[data-whatif-result]");
    var text = input.value.trim();
    if (!text || !out) { return Promise.resolve(); }
    var seq = (form._seq = (form._seq || 0) + 1);
    var params = new URLSearchParams({ backbone: $("input[name='whatif_backbone']", form).value, budget: text });
    out.classList.add("loading");
    return fetch(form.getAttribute("data-whatif-url") + "?" + params.toString(), { headers: { "Accept": "text/html" }, credentials: "same-origin" })
      .then(function (r) { return r.text(); })
      .then(function (html) {
        if (seq !== form._seq) { return; } // a newer answer is on its way
        out.innerHTML = html;
        out.classList.remove("loading");
        var summary = $("[data-whatif-budget]", out);
        var bytes = summary ? parseInt(summary.getAttribute("data-whatif-budget"), 10) : 0;
        drawWhatIf(form, bytes);
        var slider = $("[data-whatif-slider]", form);
        if (slider && bytes && doc.activeElement !== slider) {
          if (bytes > parseInt(slider.max, 10)) { slider.max = String(bytes); }
          slider.value = String(bytes);
        }
        form.dispatchEvent(new CustomEvent("coral:whatif", { bubbles: true, detail: { bytes: bytes } }));
      })
      .catch(function () { out.classList.remove("loading"); });
  }
  function rerunWhatIfs() { $all(".whatif-form").forEach(function (f) { runWhatIf(f); }); }

  $all(".whatif-form").forEach(function (form) {
    var input = $("input[name='whatif']", form);
    var slider = $("[data-whatif-slider]", form);
    var later = debounce(function () { runWhatIf(form); }, 250);
    form.addEventListener("submit", function (ev) { ev.preventDefault(); runWhatIf(form); });
    input.addEventListener("input", later);
    if (slider) {
      slider.hidden = false;
      slider.addEventListener("input", function () {
        input.value = budgetText(parseInt(slider.value, 10));
        later();
      });
    }
    runWhatIf(form);
  });

  /* ------------------------------------------------------------------ experts table */
  var region = $("[data-table-region]");
  var filters = $("[data-table-filters]");
  function loadTable(url, push, focusSort) {
    if (!region) { location.href = url; return Promise.resolve(); }
    region.classList.add("loading");
    region.setAttribute("aria-busy", "true");
    return fetch(url, { headers: { "Accept": "text/html" }, credentials: "same-origin" })
      .then(function (r) { if (!r.ok) { throw new Error("HTTP " + r.status); } return r.text(); })
      .then(function (html) {
        var fresh = parseHTML(html);
        var next = fresh.getElementById(region.id);
        if (!next) { throw new Error("no table in the answer"); }
        region.innerHTML = next.innerHTML;
        if (push === "replace-form" && filters) {
          var nf = fresh.querySelector("[data-table-filters]");
          if (nf) { filters.innerHTML = nf.innerHTML; }
        }
        var t = fresh.body.getAttribute("data-change-token");
        if (t) { live.token = t; }
        if (push === true) { history.pushState({ table: true }, "", url); }
        doc.title = fresh.title;
        if (focusSort) {
          var a = $("a[data-sort='" + focusSort + "']", region);
          if (a) { a.focus(); }
        }
        body.dispatchEvent(new CustomEvent("coral:table", { detail: { url: url } }));
      })
      .catch(function () { location.href = url; })
      .then(function () { region.classList.remove("loading"); region.removeAttribute("aria-busy"); });
  }
  if (region) {
    region.addEventListener("click", function (ev) {
      var a = ev.target.closest("a[data-sort], a[data-page-link]");
      if (!a || ev.metaKey || ev.ctrlKey || ev.shiftKey || ev.button !== 0) { return; }
      ev.preventDefault();
      loadTable(a.href, true, a.getAttribute("data-sort"));
      if (a.hasAttribute("data-page-link")) { region.scrollIntoView({ block: "start" }); }
      // Keep the hidden sort fields of the filter form in step with the table.
      var u = new URL(a.href);
      syncSortFields(u.searchParams.get("sort"), u.searchParams.get("order"));
    });
    window.addEventListener("popstate", function () { loadTable(location.href, "replace-form"); });
  }
  function syncSortFields(sort, order) {
    if (!filters) { return; }
    $all("input[type='hidden'][name='sort'], input[type='hidden'][name='order']", filters).forEach(function (i) { i.remove(); });
    if (sort) {
      [["sort", sort], ["order", order || "asc"]].forEach(function (kv) {
        var i = doc.createElement("input");
        i.type = "hidden"; i.name = kv[0]; i.value = kv[1];
        filters.appendChild(i);
      });
    }
  }
  function filterURL() {
    var params = new URLSearchParams();
    new FormData(filters).forEach(function (v, k) { if (String(v).trim() !== "") { params.append(k, String(v).trim()); } });
    var qs = params.toString();
    return filters.getAttribute("action") + (qs ? "?" + qs : "");
  }
  if (filters && region) {
    var apply = function () { loadTable(filterURL(), true); };
    filters.addEventListener("submit", function (ev) { ev.preventDefault(); apply(); });
    filters.addEventListener("change", function (ev) { if (ev.target.matches("select, input[type='checkbox']")) { apply(); } });
    filters.addEventListener("input", debounce(function (ev) { if (ev.target.matches("input[type='search'], input[type='number']")) { apply(); } }, 350));
  }

  /* ------------------------------------------------------------------ copy buttons */
  doc.addEventListener("click", function (ev) {
    var btn = ev.target.closest && ev.target.closest("[data-copy]");
    if (!btn) { return; }
    var src = $(btn.getAttribute("data-copy"));
    if (!src) { return; }
    var text = src.textContent;
    var done = function (ok) {
      var old = btn.getAttribute("data-label") || btn.textContent;
      btn.setAttribute("data-label", old);
      btn.textContent = ok ? "Copied" : "Selected: press Ctrl+C";
      setTimeout(function () { btn.textContent = old; }, 1500);
      if (!ok) {
        var range = doc.createRange();
        range.selectNodeContents(src);
        var sel = window.getSelection();
        sel.removeAllRanges();
        sel.addRange(range);
      }
    };
    if (navigator.clipboard && window.isSecureContext) {
      navigator.clipboard.writeText(text).then(function () { done(true); }, function () { done(false); });
    } else {
      done(false);
    }
  });
})();
