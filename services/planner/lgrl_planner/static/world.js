// LGRL trace viewer: a decision's world state drawn in Minigrid's colours, as inline SVG.
//
// The drawing comes from the trace's WorldState JSON alone: `cells` (one code a cell, see
// lgrl_shared.schemas.CELL_CODES) gives floor, walls, goal, lava and what is still unseen;
// `objects` give colours and door states; `agent` its cell and direction. Whatever the world
// holds that matches the subgoal's object is outlined: that is what the planner pointed at.
// Every cell is a <rect data-x data-y data-code>, so a test (or a person in devtools) can hold
// the drawing against the cells it came from. As in app.js, nothing here sets innerHTML, and
// no style attribute is written (the page's CSP allows only the stylesheet).
"use strict";

const SVG_NS = "http://www.w3.org/2000/svg";

// Minigrid's palette (minigrid.core.constants.COLORS), so a drawing looks like the env's renders.
const MINIGRID_RGB = {
  red: [255, 0, 0], green: [0, 255, 0], blue: [0, 0, 255],
  purple: [112, 39, 195], yellow: [255, 255, 0], grey: [100, 100, 100],
};
const FLOOR = "rgb(0,0,0)";
const WALL = "rgb(100,100,100)";
const GOAL = "rgb(0,255,0)";
const LAVA = "rgb(255,128,0)";
const UNSEEN = "rgb(196,200,208)";  // light grey: a fog, never mistaken for Minigrid's darker walls
const AGENT = "rgb(255,0,0)";       // Minigrid's agent is a red triangle
const TARGET = "rgb(0,229,255)";    // cyan: none of Minigrid's six colours, so never read as an object
const GRID_LINE = "rgb(48,48,48)";

const CELL_FILL = {"?": UNSEEN, ".": FLOOR, "#": WALL, "G": GOAL, "V": LAVA};
const DIRECTION_DEGREES = {east: 0, south: 90, west: 180, north: 270};
const DRAWING_PX = 384;               // the grid's longer side fits this ...
const CELL_PX_MIN = 10, CELL_PX_MAX = 32;  // ... with cells of a whole number of pixels in this range

function svg(tag, attrs, ...children) {
  const node = document.createElementNS(SVG_NS, tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value !== undefined && value !== null) node.setAttribute(key, String(value));
  }
  for (const child of children.flat()) if (child) node.append(child);
  return node;
}

function svgTitle(text) {
  const title = svg("title");
  title.textContent = text;  // a hover tip; textContent, so a colour name can never be markup
  return title;
}

function colorOf(name, scale) {
  const [r, g, b] = MINIGRID_RGB[name] || MINIGRID_RGB.grey;
  const k = scale || 1;
  return `rgb(${Math.round(r * k)},${Math.round(g * k)},${Math.round(b * k)})`;
}

function cellPixels(world) {
  const fit = Math.floor(DRAWING_PX / Math.max(world.width, world.height));
  return Math.max(CELL_PX_MIN, Math.min(CELL_PX_MAX, fit));
}

// --- the layers, each in cell units (one cell = 1 x 1 of the viewBox) --------------------------

// Without `cells` the world says nothing of the cells between its objects: they are drawn unseen.
function cellLayer(world) {
  const rows = Array.isArray(world.cells) ? world.cells : null;
  const layer = svg("g", {class: "cells", "shape-rendering": "crispEdges"});  // no seams between cells
  for (let y = 0; y < world.height; y++) {
    for (let x = 0; x < world.width; x++) {
      const code = rows ? (rows[y] || "")[x] || "?" : "?";
      // object codes (door, key, ball, box) lie on floor; the object layer draws them on it
      layer.append(svg("rect", {x, y, width: 1, height: 1, fill: CELL_FILL[code] || FLOOR, "data-x": x, "data-y": y, "data-code": code}));
    }
  }
  return layer;
}

function doorShapes(color, state) {
  if (state === "open") {  // an open doorway: floor inside the door's coloured frame
    return [svg("rect", {width: 1, height: 1, fill: FLOOR}),
      svg("rect", {x: 0.06, y: 0.06, width: 0.88, height: 0.88, fill: "none", stroke: colorOf(color), "stroke-width": 0.12})];
  }
  if (state === "locked") {  // darker leaf in a bright frame, with a keyhole
    return [svg("rect", {width: 1, height: 1, fill: colorOf(color)}),
      svg("rect", {x: 0.1, y: 0.1, width: 0.8, height: 0.8, fill: colorOf(color, 0.45)}),
      svg("circle", {cx: 0.5, cy: 0.45, r: 0.09, fill: FLOOR}),
      svg("rect", {x: 0.46, y: 0.45, width: 0.08, height: 0.2, fill: FLOOR})];
  }
  // closed: a leaf with a panel and a handle; the black panel line tells a grey door from a wall
  return [svg("rect", {width: 1, height: 1, fill: colorOf(color)}),
    svg("rect", {x: 0.16, y: 0.12, width: 0.68, height: 0.76, fill: "none", stroke: FLOOR, "stroke-width": 0.05}),
    svg("circle", {cx: 0.68, cy: 0.5, r: 0.07, fill: FLOOR})];
}

function keyShapes(color) {
  const c = colorOf(color);
  return [svg("circle", {cx: 0.5, cy: 0.27, r: 0.17, fill: c}),  // bow, with its hole
    svg("circle", {cx: 0.5, cy: 0.27, r: 0.07, fill: FLOOR}),
    svg("rect", {x: 0.43, y: 0.4, width: 0.14, height: 0.48, fill: c}),  // shaft through the centre
    svg("rect", {x: 0.57, y: 0.66, width: 0.14, height: 0.07, fill: c}),  // teeth
    svg("rect", {x: 0.57, y: 0.79, width: 0.1, height: 0.07, fill: c})];
}

function boxShapes(color) {
  return [svg("rect", {x: 0.14, y: 0.2, width: 0.72, height: 0.66, fill: colorOf(color)}),
    svg("rect", {x: 0.14, y: 0.36, width: 0.72, height: 0.05, fill: FLOOR})];  // the lid's seam
}

function lavaShapes() {
  const wave = (y) => svg("polyline", {points: `0.1,${y} 0.3,${y - 0.08} 0.5,${y} 0.7,${y - 0.08} 0.9,${y}`,
    fill: "none", stroke: FLOOR, "stroke-width": 0.05});
  return [svg("rect", {width: 1, height: 1, fill: LAVA}), wave(0.3), wave(0.8)];  // the centre stays orange
}

function objectShapes(obj) {
  switch (obj.type) {
    case "door": return doorShapes(obj.color, obj.state);
    case "key": return keyShapes(obj.color);
    case "ball": return [svg("circle", {cx: 0.5, cy: 0.5, r: 0.32, fill: colorOf(obj.color)})];
    case "box": return boxShapes(obj.color);
    case "goal": return [svg("rect", {width: 1, height: 1, fill: GOAL})];
    case "lava": return lavaShapes();
    case "wall": return [svg("rect", {width: 1, height: 1, fill: WALL})];
    default: return [svg("rect", {x: 0.3, y: 0.3, width: 0.4, height: 0.4, fill: colorOf(obj.color)})];
  }
}

function objectName(obj) {
  return [obj.state, obj.color, obj.type].filter(Boolean).join(" ");
}

function objectLayer(world) {
  return svg("g", {class: "objects"}, (world.objects || []).map((obj) => {
    const [x, y] = obj.pos;
    // objects sit on floor: under `cells` their cell is floor already, without it unseen
    return svg("g", {class: "object", transform: `translate(${x} ${y})`, "data-x": x, "data-y": y,
      "data-type": obj.type, "data-color": obj.color || "", "data-state": obj.state || ""},
      svgTitle(`${objectName(obj)} at (${x}, ${y})`),
      obj.type === "door" ? null : svg("rect", {width: 1, height: 1, fill: FLOOR}),
      objectShapes(obj));
  }));
}

function gridLines(world) {
  const d = [];
  for (let x = 0; x <= world.width; x++) d.push(`M${x} 0V${world.height}`);
  for (let y = 0; y <= world.height; y++) d.push(`M0 ${y}H${world.width}`);
  return svg("path", {class: "grid-lines", d: d.join(""), stroke: GRID_LINE, "stroke-width": 0.03, fill: "none",
    "shape-rendering": "crispEdges"});
}

// A triangle pointing east, turned to the agent's direction about the cell's centre (which it covers).
function agentShape(agent) {
  const [x, y] = agent.pos;
  const degrees = DIRECTION_DEGREES[agent.dir] || 0;
  return svg("polygon", {class: "agent", points: "0.15,0.2 0.88,0.5 0.15,0.8", fill: AGENT,
    transform: `translate(${x} ${y}) rotate(${degrees} 0.5 0.5)`, "data-x": x, "data-y": y, "data-dir": agent.dir},
    svgTitle(`the agent at (${x}, ${y}), facing ${agent.dir}`));
}

function targetLayer(targets) {
  return svg("g", {class: "targets"}, targets.map((obj) => svg("rect", {class: "target",
    x: obj.pos[0] + 0.05, y: obj.pos[1] + 0.05, width: 0.9, height: 0.9,
    fill: "none", stroke: TARGET, "stroke-width": 0.1, "data-x": obj.pos[0], "data-y": obj.pos[1]})));
}

// --- what the subgoal points at -------------------------------------------------------------

// Objects of the world that fit the subgoal's object; a reference without a colour fits any colour.
function targetsOf(world, subgoal) {
  const ref = subgoal && subgoal.object;
  if (!ref) return [];
  return (world.objects || []).filter((o) => o.type === ref.type && (!ref.color || o.color === ref.color));
}

function refName(ref) {
  return "the " + [ref.color, ref.type].filter(Boolean).join(" ");
}

function agentLine(agent) {
  const carrying = agent.carrying ? refName(agent.carrying) : "nothing";
  return `agent at (${agent.pos[0]}, ${agent.pos[1]}) facing ${agent.dir}, carrying ${carrying}`;
}

function targetLine(subgoal, targets) {
  if (!subgoal || !subgoal.object) return "no parsed subgoal: nothing outlined";
  const name = refName(subgoal.object);
  if (targets.length) return `target: ${name}, outlined in cyan` + (targets.length > 1 ? ` (${targets.length} fit)` : "");
  if (subgoal.verb === "drop") return `target: ${name}, in the agent's hands`;
  return `target: ${name}, not in the known grid yet`;
}

function fogLine(world) {
  if (!Array.isArray(world.cells)) return "this world state has no cell map: only its objects are drawn";
  if (world.observability !== "partial") return "the full grid (the rule planner's privileged view)";
  const unseen = world.cells.join("").split("?").length - 1;
  return unseen ? `light grey: ${unseen} cells not seen yet` : "every cell seen";
}

// --- the figure -----------------------------------------------------------------------------

// figure.world: the drawing of `world`, its subgoal's target outlined, and a caption in words.
function worldFigure(world, subgoal) {
  const px = cellPixels(world);
  const targets = targetsOf(world, subgoal);
  const lines = [agentLine(world.agent), targetLine(subgoal, targets), fogLine(world)];
  const drawing = svg("svg", {class: "world-grid", viewBox: `0 0 ${world.width} ${world.height}`,
    width: world.width * px, height: world.height * px, role: "img", "aria-label": lines.join("; "),
    "data-cell-px": px},
    cellLayer(world), objectLayer(world), gridLines(world), targetLayer(targets), agentShape(world.agent));
  const caption = document.createElement("figcaption");
  for (const line of lines) {
    const row = document.createElement("div");
    row.textContent = line;
    caption.append(row);
  }
  const figure = document.createElement("figure");
  figure.className = "world";
  figure.append(drawing, caption);
  return figure;
}
