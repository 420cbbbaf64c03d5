// The video view's script (crates/uspc-web/src/dashboard/media/mod.rs serves it). The player
// works without it; this only records on the <video> element whether this browser decoded
// the file (`data-playable`: "yes" once its first frame loaded, "no" on an error), its
// readyState, and what canPlayType says of H.264, so a headless check can read the outcome.
"use strict";
(function () {
  var video = document.getElementById("episode-video");
  if (!video) {
    return;
  }
  video.setAttribute(
    "data-can-play",
    video.canPlayType('video/mp4; codecs="avc1.42E01E"') || "no"
  );
  function mark(playable) {
    video.setAttribute("data-playable", playable);
    video.setAttribute("data-ready-state", String(video.readyState));
  }
  if (video.readyState >= 2) {
    mark("yes");
  }
  video.addEventListener("loadeddata", function () {
    mark("yes");
  });
  video.addEventListener("error", function () {
    mark("no");
  });
})();
