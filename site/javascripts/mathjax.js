// MathJax for the formulas that pymdownx.arithmatex marks (generic mode: \( \) and \[ \])
window.MathJax = {
  tex: { inlineMath: [["\\(", "\\)"]], displayMath: [["\\[", "\\]"]], processEscapes: true, tags: "none" },
  options: { ignoreHtmlClass: ".*|", processHtmlClass: "arithmatex" },
};
// re-typeset when Material's instant navigation swaps the page
if (typeof document$ !== "undefined") {
  document$.subscribe(() => { if (MathJax.typesetPromise) { MathJax.typesetPromise(); } });
}
