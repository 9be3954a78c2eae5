// bearloc dashboard geometry: where a site's room goes on the canvas, and where each label goes.
// Pure functions (no drawing, no DOM but a text measurer), so the page and the browser test read the same numbers.
//
// One scale for both axes: the room is drawn at its own aspect ratio whatever the canvas. The canvas is sized to
// the drawing (room plus the landmarks placed outside it, plus pixel margins for labels), never stretched to a box.
"use strict";

(function () {
  const FONT_PX = 12;
  const LABEL_H = Math.ceil(FONT_PX * 1.25); // a label's box height: the em box plus room for descenders
  const PAD = { left: 48, right: 48, top: 36, bottom: 36 }; // room for landmark and axis labels at the edges
  const CAPTION_H = 22; // a strip under the drawing for the site's size
  const MIN_W = 300, MIN_H = 160; // a canvas never narrower than its caption needs

  /** The site's drawn extent in metres: the room and every landmark with a position. */
  function boundsOf(site) {
    const placed = site.landmarks.filter(isPlaced);
    const xs = [0, site.width, ...placed.map((p) => p.x)];
    const ys = [0, site.height, ...placed.map((p) => p.y)];
    return { x0: Math.min(...xs), x1: Math.max(...xs), y0: Math.min(...ys), y1: Math.max(...ys) };
  }

  function isPlaced(lm) { return lm.x !== null && lm.x !== undefined && lm.y !== null && lm.y !== undefined; }

  /**
   * The frame of a site on a canvas of at most maxW x maxH pixels: the canvas size, ONE scale (px per metre) for
   * x and y, the offsets, and the room's rectangle in pixels. Metres are y-up, pixels y-down.
   */
  function frameOf(site, maxW, maxH) {
    const b = boundsOf(site);
    const spanX = b.x1 - b.x0, spanY = b.y1 - b.y0;
    const availW = Math.max(40, maxW - PAD.left - PAD.right);
    const availH = Math.max(40, maxH - PAD.top - PAD.bottom - CAPTION_H);
    const scale = Math.min(availW / spanX, availH / spanY);
    const drawnW = spanX * scale, drawnH = spanY * scale;
    const width = Math.max(MIN_W, Math.ceil(drawnW + PAD.left + PAD.right - 1e-6));
    const height = Math.max(MIN_H, Math.ceil(drawnH + PAD.top + PAD.bottom + CAPTION_H - 1e-6));
    // centred in what is left once the margins are taken (a narrow room on a canvas as wide as its caption)
    const ox = PAD.left + (width - PAD.left - PAD.right - drawnW) / 2;
    const oy = PAD.top + (height - PAD.top - PAD.bottom - CAPTION_H - drawnH) / 2;
    const px = (x) => ox + (x - b.x0) * scale;
    const py = (y) => oy + (b.y1 - y) * scale;
    const room = { x: px(0), y: py(site.height), w: site.width * scale, h: site.height * scale };
    return { width, height, scale, offset: { x: ox, y: oy }, bounds: b, px, py, room };
  }

  function overlaps(a, b) { return a.x < b.x + b.w && b.x < a.x + a.w && a.y < b.y + b.h && b.y < a.y + a.h; }

  function inside(box, width, height) {
    return box.x >= 0 && box.y >= 0 && box.x + box.w <= width && box.y + box.h <= height;
  }

  /**
   * Places labels inside a width x height canvas. `measure(text)` is the text's width in pixels. Each label tries
   * the top-left corners `candidates(w)` gives for its width w, in order: the first inside the canvas and clear of every label placed before
   * wins, else the first inside the canvas, else the first clamped into it. A text wider than the canvas is
   * shortened with an ellipsis. Every box placed is kept (`boxes`) for the test and for later labels to avoid.
   * `anywhere` skips the search for a clear place (the cell numbers: one place each, in their own cell, and many).
   */
  function labelPlacer(width, height, measure) {
    const boxes = [];
    function fit(text) {
      let t = text;
      while (t.length > 1 && measure(t) + 2 > width) t = t.slice(0, -2) + "…";
      return t;
    }
    function place(kind, text, candidates, anywhere = false) {
      const t = fit(text);
      const w = Math.ceil(measure(t)), h = LABEL_H;
      const boxesAt = candidates(w).map(([x, y]) => ({ x, y, w, h }));
      const clear = anywhere
        ? undefined
        : boxesAt.find((b) => inside(b, width, height) && !boxes.some((o) => overlaps(b, o)));
      const within = boxesAt.find((b) => inside(b, width, height));
      let box = clear || within;
      if (!box) {
        const c = boxesAt[0];
        box = { x: Math.min(Math.max(0, c.x), width - w), y: Math.min(Math.max(0, c.y), height - h), w, h };
      }
      const placed = { kind, text: t, ...box };
      boxes.push(placed);
      return placed;
    }
    return { place, boxes };
  }

  /** Candidate corners for a label of width w beside a point (x, y) at distance r: right, left, above, below. */
  function around(x, y, w, r) {
    return [
      [x + r, y - LABEL_H / 2],
      [x - r - w, y - LABEL_H / 2],
      [x - w / 2, y - r - LABEL_H],
      [x - w / 2, y + r],
    ];
  }

  window.bearlocLayout = { FONT_PX, LABEL_H, CAPTION_H, PAD, boundsOf, frameOf, labelPlacer, around, isPlaced, inside };
})();
