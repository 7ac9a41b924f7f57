// The review map's script (changedet.patches.review_map): draws the page's data with the vendored Leaflet.
// Region-frame metres on L.CRS.Simple ([lat, lng] = [y, x]); no tiles, no network.
(function () {
  "use strict";
  var data = JSON.parse(document.getElementById("review-data").textContent);
  var st = data.style;
  var params = new URLSearchParams(window.location.search);
  var order = ["evidence", "prior", "drives", "patched"];  // bottom to top
  var names = {evidence: "erroneous evidence per tile", prior: "prior (version " + data.base_version + ")",
               drives: "drives (observations per log)", patched: "patched map"};
  var bare = params.get("controls") === "0";  // no zoom buttons, layer switch, title or legend (screenshots)
  if (/^\d+x\d+$/.test(params.get("size") || "")) {  // a fixed map size in px (the same in every browser window)
    var wh = params.get("size").split("x"), box0 = document.getElementById("map").style;
    box0.right = "auto"; box0.bottom = "auto"; box0.width = wh[0] + "px"; box0.height = wh[1] + "px";
  }
  var shown = order;
  if (params.has("layers")) {
    var want = params.get("layers").split(",");
    shown = order.filter(function (n) { return want.indexOf(n) >= 0; });
  }

  var map = L.map("map", {crs: L.CRS.Simple, minZoom: -10, maxZoom: 8, zoomSnap: 0.25, attributionControl: false,
                          zoomControl: !bare,
                          fadeAnimation: false, zoomAnimation: false, markerZoomAnimation: false});
  order.forEach(function (n, i) { map.createPane(n).style.zIndex = String(410 + 10 * i); });

  function tip(f, layer) {
    if (f.properties && f.properties.tip) { layer.bindTooltip(f.properties.tip, {sticky: true}); }
  }
  function lineStyle(f, weight, opacity) {
    return {color: f.properties.colour, weight: weight, opacity: opacity, fillColor: f.properties.colour,
            fillOpacity: st.fill_opacity, dashArray: f.properties.dashed ? "8 6" : null};
  }

  var popups = {};
  data.patches.forEach(function (p) { popups[p.id] = p.popup; });
  var patchLayers = {};  // patch id -> its op features

  var layers = {
    evidence: L.geoJSON(data.layers.evidence, {pane: "evidence", onEachFeature: tip, style: function (f) {
      return {color: "#888888", weight: 0.5, fillColor: f.properties.colour, fillOpacity: st.choropleth_opacity};
    }}),
    prior: L.geoJSON(data.layers.prior, {pane: "prior", onEachFeature: tip, style: function (f) {
      return lineStyle(f, st.prior_weight, 1.0);
    }}),
    drives: L.geoJSON(data.layers.drives, {pane: "drives", interactive: false, style: function (f) {
      return {color: f.properties.colour, weight: st.drive_weight, opacity: st.drive_opacity, fill: false};
    }}),
    patched: L.featureGroup()
  };
  L.geoJSON(data.patch_tiles, {pane: "patched", interactive: false, style: function () {
    return {color: st.tile_edge, weight: 1, dashArray: "2 4", fill: false};
  }}).addTo(layers.patched);
  L.geoJSON(data.layers.patched, {pane: "patched", style: function (f) {
    return f.properties.patch ? lineStyle(f, st.op_weight, 1.0) : lineStyle(f, st.prior_weight, f.properties.opacity);
  }, onEachFeature: function (f, layer) {
    var pid = f.properties.patch;
    if (pid) {
      layer.bindPopup(popups[pid], {maxWidth: st.popup_max, autoPan: true});
      layer.on("popupopen", function () { document.body.setAttribute("data-popup", pid); });
      (patchLayers[pid] = patchLayers[pid] || []).push(layer);
    }
    tip(f, layer);
  }}).addTo(layers.patched);

  var overlays = {};
  order.forEach(function (n) {
    overlays[names[n]] = layers[n];
    if (shown.indexOf(n) >= 0) { layers[n].addTo(map); }
  });
  if (!bare) { L.control.layers(null, overlays, {collapsed: false, position: "topright"}).addTo(map); }

  function control(position, cls, inner) {
    var c = L.control({position: position});
    if (bare) { return c; }
    c.onAdd = function () {
      var div = L.DomUtil.create("div", cls);
      div.innerHTML = inner;
      L.DomEvent.disableClickPropagation(div);
      return div;
    };
    return c.addTo(map);
  }
  function esc(s) {
    return String(s).replace(/[&<>"']/g, function (c) {
      return {"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c];
    });
  }
  function swatches(rows, fmt) {
    return rows.map(function (r) { return '<i style="background:' + esc(r[1]) + '"></i>' + esc(fmt(r)); }).join("<br>");
  }
  control("bottomright", "map-title", "<b>" + esc(document.title) + "</b><br>" + data.patches.length +
          " patch(es); region-frame metres, click an operation to see its patch");
  var lg = data.legend;
  var bins = lg.evidence.map(function (r, i) { return [i, r[0], r[1]]; });
  control("bottomleft", "map-legend",
          "<b>erroneous cells per tile</b><br>" + bins.map(function (b) {
            return '<i style="background:' + esc(b[1]) + '"></i>&le; ' + (100 * b[2]).toFixed(1) + " %";
          }).join("<br>") + "<br><b>classes</b><br>" + swatches(lg.classes, function (r) { return r[0]; }) +
          "<br><b>operations</b><br>" + swatches(lg.ops, function (r) { return r[0]; }) +
          (lg.drives.length ? "<br><b>drives</b><br>" + swatches(lg.drives.slice(0, 10), function (r) { return r[0]; })
           : ""));

  map.fitBounds(data.bounds);

  // what was drawn, for a test or a curious user: features and their box in page pixels per shown layer
  function box(layer) {
    var b = layer.getBounds();
    if (!b.isValid()) { return ""; }
    var p0 = map.latLngToContainerPoint(b.getSouthWest()), p1 = map.latLngToContainerPoint(b.getNorthEast());
    var r = map.getContainer().getBoundingClientRect();
    return [Math.floor(r.left + Math.min(p0.x, p1.x)), Math.floor(r.top + Math.min(p0.y, p1.y)),
            Math.ceil(r.left + Math.max(p0.x, p1.x)), Math.ceil(r.top + Math.max(p0.y, p1.y))].join(",");
  }
  function count(layer) {
    var n = 0;
    layer.eachLayer(function (l) { n += l.getLayers ? count(l) : 1; });
    return n;
  }
  shown.forEach(function (n) {
    document.body.setAttribute("data-drawn-" + n, String(count(layers[n])));
    document.body.setAttribute("data-bbox-" + n, box(layers[n]));
  });

  var find = function (pid) { return data.patches.filter(function (p) { return p.id === pid; })[0]; };
  if (params.has("patch") && find(params.get("patch")) && patchLayers[params.get("patch")]) {
    var p = find(params.get("patch"));
    map.fitBounds(p.bounds);
    patchLayers[p.id][0].openPopup();
  }
  if (params.has("click") && find(params.get("click")) && find(params.get("click")).click) {
    // a user's click in the middle of the patch's first operation, through the browser's own hit testing
    var c = find(params.get("click")).click;
    var pt = map.latLngToContainerPoint(L.latLng(c[1], c[0]));
    var rect = map.getContainer().getBoundingClientRect();
    var x = rect.left + pt.x, y = rect.top + pt.y;
    var target = document.elementFromPoint(x, y);
    document.body.setAttribute("data-clicked", target ? target.tagName.toLowerCase() : "nothing");
    if (target) {
      ["mousedown", "mouseup", "click"].forEach(function (type) {
        target.dispatchEvent(new MouseEvent(type, {clientX: x, clientY: y, bubbles: true, cancelable: true,
                                                   view: window, button: 0}));
      });
    }
  }
  document.body.setAttribute("data-map-ready", "1");
})();
