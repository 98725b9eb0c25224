// orgdata view: the whole script. Filters apply when changed; a picture that fails shows why.
(function () {
  "use strict";
  var form = document.getElementById("filters");
  if (form) {
    form.querySelectorAll("select").forEach(function (s) {
      s.addEventListener("change", function () { form.submit(); });
    });
  }
  function failed(img) {
    img.dataset.state = "error";
    var card = img.closest(".card, .picture");
    if (!card || card.classList.contains("error")) { return; }
    card.classList.add("error");
    fetch(img.src).then(function (r) { return r.text(); }).then(function (t) {
      var p = document.createElement("p");
      p.className = "reason";
      p.textContent = t;
      card.appendChild(p);
    });
  }
  document.querySelectorAll("img").forEach(function (img) {
    if (img.complete && img.getAttribute("loading") !== "lazy") {
      if (img.naturalWidth > 0) { img.dataset.state = "ok"; } else { failed(img); }
    }
    img.addEventListener("load", function () { img.dataset.state = "ok"; });
    img.addEventListener("error", function () { failed(img); });
  });
})();
