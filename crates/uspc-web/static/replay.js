// The replay view's slider (crates/uspc-web/src/dashboard/replays.rs serves it; it is the only
// script the dashboard runs). The page is whole without it: the picture numbers the steps and
// the table lists them. This only moves the marker to step k's point, copies step k's table
// row into the readout, and keeps `#step=k` in the address so a link opens at that step.
"use strict";
(function () {
  var slider = document.getElementById("replay-step");
  var rows = document.querySelectorAll("#replay-steps tr[data-step]");
  var readout = document.querySelectorAll("#replay-now [data-col]");
  var marker = document.querySelector(".replay-marker");
  if (!slider || rows.length === 0) {
    return;
  }
  var last = rows.length - 1;

  // `#step=K`, clamped to 0..=T; anything else is step 0.
  function fromFragment() {
    var m = /^#step=(-?\d+)$/.exec(window.location.hash);
    var k = m ? parseInt(m[1], 10) : 0;
    return Math.max(0, Math.min(isFinite(k) ? k : 0, last));
  }

  // Step k's point carries data-step; a step without one (toy-1d's reset) hides the marker.
  function moveMarker(k) {
    if (!marker) {
      return;
    }
    var dot = document.querySelector('.replay-step[data-step="' + k + '"]');
    if (dot) {
      marker.setAttribute("cx", dot.getAttribute("cx"));
      marker.setAttribute("cy", dot.getAttribute("cy"));
    }
    marker.setAttribute("visibility", dot ? "visible" : "hidden");
    marker.setAttribute("data-step", String(k));
  }

  // The readout's cells take the text of the same columns of step k's row.
  function showValues(k) {
    var row = rows[k];
    readout.forEach(function (cell) {
      var col = cell.getAttribute("data-col");
      var from = row.querySelector('[data-col="' + col + '"]');
      cell.textContent = from ? from.textContent : "";
    });
  }

  function show(k) {
    slider.value = String(k);
    moveMarker(k);
    showValues(k);
  }

  slider.disabled = false;
  slider.addEventListener("input", function () {
    var k = Number(slider.value);
    show(k);
    // Replaced, not pushed: dragging the slider must not fill the history.
    window.history.replaceState(null, "", "#step=" + k);
  });
  window.addEventListener("hashchange", function () {
    show(fromFragment());
  });
  show(fromFragment());
})();
