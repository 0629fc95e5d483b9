// msg-server scene-graph viewer: vanilla JS, one canvas, no dependencies.
// Data: GET <session>/view/lod.json (node-link + image sizes, the place edges ranked
// strongest first, a page at a time), live deltas from GET <session>/events (SSE), previews
// from GET <session>/frames/<id>/thumbnail.
// Large graphs (over LARGE_NODES nodes, or more place edges than one page) are drawn with
// less detail so the first picture comes at once: the first page of edges, then the next
// pages added while it is on screen, up to EDGE_BUDGET (?edges=N); Barnes-Hut repulsion
// instead of all pairs; places start beside their strongest earlier neighbour; boxes shrink
// with the view and show thumbnails only once zoomed in (wheel zooms, drag pans,
// double-click fits again); edges are stroked in a few batches, off-screen ones skipped.
// After every render <body> carries data-rendered-nodes / data-rendered-edges (what was
// drawn, after the object filter), data-place-edges-loaded / data-place-edges-total and,
// from the first picture with nodes on, data-first-paint-ms; the browser tests read them.
(function () {
  'use strict';

  const body = document.body;
  const session = body.dataset.session;
  const base = '/v1/sessions/' + encodeURIComponent(session);
  const params = new URLSearchParams(location.search);
  const canvas = document.getElementById('graph');
  const ctx = canvas.getContext('2d');
  const hover = document.getElementById('hover');
  const hoverCanvas = document.getElementById('hover-frame');
  const hoverCaption = document.getElementById('hover-caption');
  const filterSelect = document.getElementById('object-filter');

  const PLACE_W = 36, PLACE_H = 27, OBJECT_R = 6;
  // Level of detail: place edges per request, most held at once, and when a graph is large.
  const EDGE_PAGE = 20000;
  const EDGE_BUDGET = budgetParam(params.get('edges'), 100000);
  const LARGE_NODES = 1500;
  // Smallest on-screen place box that shows its thumbnail, most object labels drawn, and the
  // Barnes-Hut opening criterion (theta 0.9, squared).
  const THUMB_MIN_PX = 16, LABEL_BUDGET = 300, THETA2 = 0.81;
  // Repulsion reach in a large graph (layout units): all-pairs repulsion over thousands of
  // places would blow the picture up to a thin rim; nearby places still keep apart.
  const REPULSION_REACH = 400;
  const EDGE_SHADES = 10;
  // Layout constants, in layout units (the view is fitted to the nodes afterwards).
  const REPULSION = 900, SPRING = 0.04, REST_PP = 40, REST_PO = 22, GRAVITY = 0.004, DAMPING = 0.6;

  const nodes = new Map();   // id -> node
  const links = new Map();   // key -> link
  const thumbs = new Map();  // frame id -> Image
  let filterObject = params.get('object') || '';
  let alpha = 1;
  let framePending = false;
  let view = { scale: 1, ox: 0, oy: 0 };
  let visible = { nodes: [], links: [] };
  let hovered = null;
  // The ranked place edges: how many the graph has and the offset of the next page (null:
  // all loaded). A new full load bumps `generation`, so pages of an older one are dropped.
  let lod = { total: 0, next: null };
  let generation = 0;
  let placeEdges = 0;
  // Set by zoom and pan; null fits the view to the nodes.
  let userView = null;
  let firstPaint = false;

  function budgetParam(v, fallback) {
    const n = parseInt(v || '', 10);
    return Number.isFinite(n) && n >= 0 ? n : fallback;
  }

  function isLarge() { return nodes.size > LARGE_NODES || lod.total > EDGE_PAGE; }

  function linkKey(a, b) { return a < b ? a + '|' + b : b + '|' + a; }

  // Deterministic jitter so layouts (and screenshots) repeat.
  function jitter(s) {
    let h = 2166136261;
    for (let i = 0; i < s.length; i++) { h ^= s.charCodeAt(i); h = Math.imul(h, 16777619); }
    return ((h >>> 0) / 4294967296) - 0.5;
  }

  // `#id class`: the class part of the object's uniq (`<class>:<source>`), when it has one.
function objectName(o) {
  return '#' + o.objectId + (o.uniq ? ' ' + o.uniq.split(':')[0] : '');
}

function objectColor(id) {
    return 'hsl(' + ((id * 137.508) % 360).toFixed(1) + ', 70%, 45%)';
  }

  function placeNodeId(index) { return 'place:' + index; }
  function objectNodeId(id) { return 'object:' + id; }

  // Places start on a spiral in arrival order (the camera path), objects beside the place
  // they were first seen in.
  function initialPosition(n) {
    if (n.type === 'place') {
      const t = n.index * 0.5;
      const r = 20 + 6 * Math.sqrt(n.index + 1) * 8;
      return { x: r * Math.cos(t), y: r * Math.sin(t) };
    }
    const first = n.appearances && n.appearances[0];
    const anchor = first && nodes.get(placeNodeId(first.place_index));
    const ax = anchor ? anchor.x : 0, ay = anchor ? anchor.y : 0;
    return { x: ax + 30 * jitter(n.id + 'x'), y: ay + 30 * jitter(n.id + 'y') };
  }

  function upsertNode(fields) {
    let n = nodes.get(fields.id);
    if (!n) {
      n = Object.assign({ vx: 0, vy: 0 }, fields);
      Object.assign(n, initialPosition(n));
      nodes.set(n.id, n);
    } else {
      Object.assign(n, fields);
    }
    return n;
  }

  function upsertLink(fields) {
    const key = linkKey(fields.source, fields.target);
    const old = links.get(key);
    if (!old && fields.type === 'place-place') placeEdges++;
    links.set(key, Object.assign(old || {}, fields, { key: key, s: nodes.get(fields.source), t: nodes.get(fields.target) }));
  }

  function addLink(l) {
    upsertLink({ source: l.source, target: l.target, type: l.type, similarity: l.similarity, bbox: l.bbox || null });
  }

  // Replaces the graph with the server's (the first page of a level-of-detail answer),
  // keeping the positions of nodes already placed.
  function setGraph(g) {
    const seen = new Set();
    const fresh = [];
    // Places first: objects are positioned next to them.
    const ordered = g.nodes.filter(n => n.type === 'place').concat(g.nodes.filter(n => n.type !== 'place'));
    for (const n of ordered) {
      seen.add(n.id);
      if (!nodes.has(n.id)) fresh.push(n.id);
      upsertNode(n.type === 'place'
        ? { id: n.id, type: 'place', index: n.index, frameId: n.frame_id, imageSize: n.image_size || null }
        : { id: n.id, type: 'object', objectId: n.object_id, label: n.label, uniq: n.uniq, appearances: n.appearances || [] });
    }
    for (const id of Array.from(nodes.keys())) if (!seen.has(id)) nodes.delete(id);
    links.clear();
    placeEdges = 0;
    for (const l of g.links) addLink(l);
    lod = g.lod ? { total: g.lod.place_edges, next: g.lod.next_offset } : { total: placeEdges, next: null };
    if (isLarge()) placeNearNeighbours(fresh.map(id => nodes.get(id)));
    refreshFilterOptions();
  }

  // A large graph's spiral would scatter similar places over the whole picture and take the
  // layout hundreds of steps to gather; each new place starts beside its strongest earlier
  // neighbour instead (revisits join, a camera path stays a path), objects beside their
  // first place as before.
  function placeNearNeighbours(fresh) {
    const best = new Map();
    for (const l of links.values()) {
      if (l.type !== 'place-place' || !l.s || !l.t) continue;
      const early = l.s.index < l.t.index ? l.s : l.t, late = early === l.s ? l.t : l.s;
      const b = best.get(late.id);
      if (!b || l.similarity > b.similarity) best.set(late.id, { other: early, similarity: l.similarity });
    }
    const places = fresh.filter(n => n.type === 'place').sort((a, b) => a.index - b.index);
    for (const p of places) {
      const b = best.get(p.id);
      if (b) { p.x = b.other.x + 30 * jitter(p.id + 'x'); p.y = b.other.y + 30 * jitter(p.id + 'y'); }
    }
    for (const o of fresh) if (o.type === 'object') Object.assign(o, initialPosition(o));
  }

  // The next pages of ranked place edges, one per animation frame, up to the budget.
  async function loadMore(gen) {
    while (gen === generation && lod.next !== null && lod.next < EDGE_BUDGET) {
      const limit = Math.min(EDGE_PAGE, EDGE_BUDGET - lod.next);
      const r = await fetch(base + '/view/lod.json?offset=' + lod.next + '&limit=' + limit, { cache: 'no-store' });
      if (!r.ok) return;
      const page = await r.json();
      if (gen !== generation) return;
      for (const l of page.links) if (nodes.has(l.source) && nodes.has(l.target)) addLink(l);
      lod = { total: page.lod.place_edges, next: page.lod.next_offset };
      alpha = Math.max(alpha, 0.1);
      scheduleFrame();
      await new Promise(resolve => requestAnimationFrame(resolve));
    }
  }

  // A live delta: adds what it names at once; labels and boxes come with the next full fetch.
  function applyDelta(d) {
    const pid = placeNodeId(d.place_index);
    upsertNode({ id: pid, type: 'place', index: d.place_index, frameId: d.frame_id });
    // A large graph keeps to its edge budget; the next full load brings the strongest.
    for (const e of d.place_edges || []) {
      if (isLarge() && placeEdges >= EDGE_BUDGET) break;
      upsertLink({ source: placeNodeId(e.other_index), target: pid, type: 'place-place', similarity: e.similarity });
    }
    for (const a of d.assignments || []) {
      const oid = objectNodeId(a.object_id);
      const o = upsertNode({ id: oid, type: 'object', objectId: a.object_id });
      if (!o.appearances) o.appearances = [{ place_index: d.place_index, frame_id: d.frame_id }];
      upsertLink({ source: pid, target: oid, type: 'place-object' });
    }
    alpha = Math.max(alpha, 0.3);
    scheduleRefetch();
    scheduleFrame();
  }

  function refreshFilterOptions() {
    const objects = Array.from(nodes.values()).filter(n => n.type === 'object').sort((a, b) => a.objectId - b.objectId);
    if (filterSelect.options.length - 1 === objects.length) return;
    const keep = filterObject;
    filterSelect.length = 1;
    for (const o of objects) {
      const opt = document.createElement('option');
      opt.value = String(o.objectId);
      opt.textContent = '#' + o.objectId + (o.uniq ? ' ' + o.uniq.split(':')[0] : '');
      filterSelect.appendChild(opt);
    }
    filterSelect.value = keep;
  }

  function computeVisible() {
    if (filterObject === '' || !nodes.has(objectNodeId(filterObject))) {
      return { nodes: Array.from(nodes.values()), links: Array.from(links.values()) };
    }
    const oid = objectNodeId(filterObject);
    const keep = new Set([oid]);
    for (const l of links.values()) if (l.target === oid || l.source === oid) { keep.add(l.source); keep.add(l.target); }
    return {
      nodes: Array.from(keep, id => nodes.get(id)).filter(Boolean),
      links: Array.from(links.values()).filter(l => keep.has(l.source) && keep.has(l.target) &&
        (l.type === 'place-place' || l.source === oid || l.target === oid)),
    };
  }

  function tick(a) {
    const arr = Array.from(nodes.values());
    const large = arr.length > LARGE_NODES;
    if (large) repulseApprox(arr, a); else repulseExact(arr, a);
    for (const l of links.values()) {
      const s = l.s, t = l.t;
      if (!s || !t) continue;
      const dx = t.x - s.x, dy = t.y - s.y;
      const d = Math.sqrt(dx * dx + dy * dy) || 1;
      const rest = l.type === 'place-place' ? REST_PP : REST_PO;
      const f = SPRING * a * (d - rest) / d;
      // In a large graph the places are laid out by their own edges and an object follows
      // the places it was seen in (one seen in a thousand places would pull them all in).
      if (large && l.type === 'place-object') {
        if (s.type === 'object') { s.vx += dx * f; s.vy += dy * f; } else { t.vx -= dx * f; t.vy -= dy * f; }
        continue;
      }
      s.vx += dx * f; s.vy += dy * f; t.vx -= dx * f; t.vy -= dy * f;
    }
    for (const p of arr) {
      p.vx = (p.vx - p.x * GRAVITY * a) * DAMPING;
      p.vy = (p.vy - p.y * GRAVITY * a) * DAMPING;
      // Bounded steps keep a crowded start from exploding.
      p.x += Math.max(-20, Math.min(20, p.vx));
      p.y += Math.max(-20, Math.min(20, p.vy));
    }
  }

  // Every pair: O(n^2), exact; what small graphs have always been laid out with.
  function repulseExact(arr, a) {
    const n = arr.length;
    for (let i = 0; i < n; i++) {
      const p = arr[i];
      for (let j = i + 1; j < n; j++) {
        const q = arr[j];
        let dx = p.x - q.x, dy = p.y - q.y;
        let d2 = dx * dx + dy * dy;
        if (d2 < 1) { dx = jitter(p.id + q.id); dy = jitter(q.id + p.id); d2 = 1; }
        const f = REPULSION * a / d2;
        p.vx += dx * f; p.vy += dy * f; q.vx -= dx * f; q.vy -= dy * f;
      }
    }
  }

  // Barnes-Hut: a quadtree of the nodes; a cell far enough away (size / distance < theta)
  // pushes as one body at its centre of mass. O(n log n) per step, in flat typed arrays.
  const bh = { cap: 0, child: null, mass: null, sx: null, sy: null, leaf: null, half: null, cells: 0 };
  const BH_EMPTY = -1, BH_INNER = -2, BH_MAX_DEPTH = 48;

  function bhGrow(cap) {
    const old = bh;
    const next = {
      child: new Int32Array(4 * cap), mass: new Float64Array(cap), sx: new Float64Array(cap),
      sy: new Float64Array(cap), leaf: new Int32Array(cap), half: new Float64Array(cap),
    };
    if (old.cap) {
      next.child.set(old.child); next.mass.set(old.mass); next.sx.set(old.sx);
      next.sy.set(old.sy); next.leaf.set(old.leaf); next.half.set(old.half);
    }
    Object.assign(bh, next, { cap: cap });
  }

  function bhCell(half) {
    if (bh.cells === bh.cap) bhGrow(Math.max(1024, bh.cap * 2));
    const c = bh.cells++;
    bh.child.fill(-1, 4 * c, 4 * c + 4);
    bh.mass[c] = 0; bh.sx[c] = 0; bh.sy[c] = 0; bh.leaf[c] = BH_EMPTY; bh.half[c] = half;
    return c;
  }

  function bhInsert(arr, i, cx, cy, half) {
    const px = arr[i].x, py = arr[i].y;
    let c = 0, depth = 0;
    for (;;) {
      bh.mass[c] += 1; bh.sx[c] += px; bh.sy[c] += py;
      const j = bh.leaf[c];
      if (j === BH_EMPTY) { bh.leaf[c] = i; return; }
      if (j >= 0) {
        // Coincident nodes would split forever: deep enough, they share the leaf.
        if (depth >= BH_MAX_DEPTH) return;
        bh.leaf[c] = BH_INNER;
        const qj = (arr[j].x >= cx ? 1 : 0) + (arr[j].y >= cy ? 2 : 0);
        const k = bhCell(half / 2);
        bh.child[4 * c + qj] = k;
        bh.leaf[k] = j; bh.mass[k] = 1; bh.sx[k] = arr[j].x; bh.sy[k] = arr[j].y;
      }
      const q = (px >= cx ? 1 : 0) + (py >= cy ? 2 : 0);
      half /= 2;
      cx += (q & 1) ? half : -half;
      cy += (q & 2) ? half : -half;
      depth++;
      let k = bh.child[4 * c + q];
      if (k < 0) {
        k = bhCell(half);
        bh.child[4 * c + q] = k;
        bh.leaf[k] = i; bh.mass[k] = 1; bh.sx[k] = px; bh.sy[k] = py;
        return;
      }
      c = k;
    }
  }

  // Within REPULSION_REACH only.
  function repulseApprox(arr, a) {
    const reach2 = REPULSION_REACH * REPULSION_REACH;
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    for (const p of arr) { x0 = Math.min(x0, p.x); y0 = Math.min(y0, p.y); x1 = Math.max(x1, p.x); y1 = Math.max(y1, p.y); }
    const half = Math.max(x1 - x0, y1 - y0, 1) / 2 + 1;
    const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
    bh.cells = 0;
    bhCell(half);
    for (let i = 0; i < arr.length; i++) bhInsert(arr, i, cx, cy, half);
    const stack = [];
    for (let i = 0; i < arr.length; i++) {
      const p = arr[i];
      let fx = 0, fy = 0;
      stack.push(0);
      while (stack.length) {
        const c = stack.pop();
        const m = bh.mass[c];
        if (m === 0 || bh.leaf[c] === i) continue;
        let dx = p.x - bh.sx[c] / m, dy = p.y - bh.sy[c] / m;
        let d2 = dx * dx + dy * dy;
        const size = 2 * bh.half[c];
        if (bh.leaf[c] >= 0 || size * size < THETA2 * d2) {
          if (d2 > reach2) continue;
          if (d2 < 1) { dx = jitter(p.id) || 0.5; dy = jitter(p.id + 'y') || 0.5; d2 = 1; }
          const f = REPULSION * a * m / d2;
          fx += dx * f; fy += dy * f;
        } else if (d2 > (REPULSION_REACH + size) * (REPULSION_REACH + size)) {
          continue;
        } else {
          for (let q = 0; q < 4; q++) { const k = bh.child[4 * c + q]; if (k >= 0) stack.push(k); }
        }
      }
      p.vx += fx; p.vy += fy;
    }
  }

  // Runs the layout for up to `ms` milliseconds and `steps` steps, cooling as it goes.
  function settle(ms, steps) {
    const until = performance.now() + ms;
    for (let i = 0; i < steps && alpha > 0.02 && performance.now() < until; i++) { tick(alpha); alpha *= 0.985; }
  }

  function thumbnail(frameId) {
    let img = thumbs.get(frameId);
    if (!img) {
      img = new Image();
      img.onload = scheduleFrame;
      img.onerror = () => { img.failed = true; };
      img.src = base + '/frames/' + encodeURIComponent(frameId) + '/thumbnail';
      thumbs.set(frameId, img);
    }
    return img.complete && !img.failed && img.naturalWidth > 0 ? img : null;
  }

  function fitView(list, w, h) {
    if (list.length === 0) { view = { scale: 1, ox: w / 2, oy: h / 2 }; return; }
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    for (const n of list) { x0 = Math.min(x0, n.x); y0 = Math.min(y0, n.y); x1 = Math.max(x1, n.x); y1 = Math.max(y1, n.y); }
    const pad = 40;
    const scale = Math.min((w - 2 * pad) / Math.max(x1 - x0, 1), (h - 2 * pad) / Math.max(y1 - y0, 1), 4);
    view = { scale: scale, ox: w / 2 - scale * (x0 + x1) / 2, oy: h / 2 - scale * (y0 + y1) / 2 };
  }

  function sx(n) { return n.x * view.scale + view.ox; }
  function sy(n) { return n.y * view.scale + view.oy; }

  function render() {
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr);
    }
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = '#f6f6f4';
    ctx.fillRect(0, 0, w, h);
    visible = computeVisible();
    if (userView) view = userView; else fitView(visible.nodes, w, h);
    const large = isLarge();
    const edges = large ? drawEdgesBatched(w, h) : drawEdges();
    const objects = drawObjects(w, h, large);
    const places = drawPlaces(w, h, large);
    const truncated = lod.next !== null || placeEdges < lod.total;
    document.getElementById('counts').textContent =
      places + ' places, ' + objects + ' objects, ' + edges + ' edges' +
      (truncated ? ' (strongest ' + placeEdges + ' of ' + lod.total + ' place edges)' : '') +
      (filterObject !== '' ? ' (object #' + filterObject + ')' : '');
    body.dataset.renderedNodes = String(places + objects);
    body.dataset.renderedEdges = String(edges);
    body.dataset.placeEdgesLoaded = String(placeEdges);
    body.dataset.placeEdgesTotal = String(lod.total);
    body.dataset.status = 'ready';
    if (!firstPaint && visible.nodes.length > 0) {
      firstPaint = true;
      body.dataset.firstPaintMs = String(Math.round(performance.now()));
    }
  }

  function edgeStyle(l, s, t) {
    if (l.type === 'place-place') {
      ctx.strokeStyle = 'rgba(60,60,60,' + (0.12 + 0.5 * Math.max(0, Math.min(1, l.similarity || 0))).toFixed(3) + ')';
      ctx.lineWidth = 1;
    } else {
      ctx.strokeStyle = objectColor((s.type === 'object' ? s : t).objectId);
      ctx.globalAlpha = 0.45;
      ctx.lineWidth = 1;
    }
  }

  // One stroke per edge: small graphs.
  function drawEdges() {
    let edges = 0;
    for (const l of visible.links) {
      const s = l.s, t = l.t;
      if (!s || !t) continue;
      edgeStyle(l, s, t);
      ctx.beginPath(); ctx.moveTo(sx(s), sy(s)); ctx.lineTo(sx(t), sy(t)); ctx.stroke();
      ctx.globalAlpha = 1;
      edges++;
    }
    return edges;
  }

  // One path per shade (place edges) or per object colour, skipping edges that cannot
  // cross the view: large graphs.
  function drawEdgesBatched(w, h) {
    const shades = [];
    for (let i = 0; i <= EDGE_SHADES; i++) shades.push(new Path2D());
    const byObject = new Map();
    let edges = 0;
    for (const l of visible.links) {
      const s = l.s, t = l.t;
      if (!s || !t) continue;
      edges++;
      const x1 = sx(s), y1 = sy(s), x2 = sx(t), y2 = sy(t);
      if ((x1 < 0 && x2 < 0) || (x1 > w && x2 > w) || (y1 < 0 && y2 < 0) || (y1 > h && y2 > h)) continue;
      let path;
      if (l.type === 'place-place') {
        path = shades[Math.round(EDGE_SHADES * Math.max(0, Math.min(1, l.similarity || 0)))];
      } else {
        const id = (s.type === 'object' ? s : t).objectId;
        path = byObject.get(id);
        if (!path) { path = new Path2D(); byObject.set(id, path); }
      }
      path.moveTo(x1, y1); path.lineTo(x2, y2);
    }
    ctx.lineWidth = 1;
    shades.forEach((path, i) => {
      ctx.strokeStyle = 'rgba(60,60,60,' + (0.12 + 0.5 * i / EDGE_SHADES).toFixed(3) + ')';
      ctx.stroke(path);
    });
    ctx.globalAlpha = 0.45;
    for (const [id, path] of byObject) { ctx.strokeStyle = objectColor(id); ctx.stroke(path); }
    ctx.globalAlpha = 1;
    return edges;
  }

  function onScreen(x, y, w, h, margin) {
    return x >= -margin && y >= -margin && x <= w + margin && y <= h + margin;
  }

  function drawObjects(w, h, large) {
    const shown = visible.nodes.filter(n => n.type === 'object');
    // Labels of a crowd are unreadable and cost a text draw each; zooming in brings them.
    const labelled = !large || shown.filter(n => onScreen(sx(n), sy(n), w, h, 0)).length <= LABEL_BUDGET;
    ctx.font = '10px sans-serif';
    for (const n of shown) {
      const x = sx(n), y = sy(n);
      if (large && !onScreen(x, y, w, h, 2 * OBJECT_R)) continue;
      ctx.fillStyle = objectColor(n.objectId);
      ctx.beginPath(); ctx.arc(x, y, OBJECT_R, 0, 2 * Math.PI); ctx.fill();
      if (labelled || n === hovered) {
        ctx.fillStyle = '#222';
        ctx.fillText(objectName(n), x + OBJECT_R + 1, y + 3);
      }
    }
    return shown.length;
  }

  // Small graphs: every place a thumbnail-sized box, drawn one by one.
  function drawPlaces(w, h, large) {
    if (large) return drawPlacesBatched(w, h);
    let count = 0;
    for (const n of visible.nodes) {
      if (n.type !== 'place') continue;
      const x = sx(n) - PLACE_W / 2, y = sy(n) - PLACE_H / 2;
      const img = thumbnail(n.frameId);
      if (img) ctx.drawImage(img, x, y, PLACE_W, PLACE_H);
      else { ctx.fillStyle = '#c9ccd2'; ctx.fillRect(x, y, PLACE_W, PLACE_H); }
      ctx.strokeStyle = n === hovered ? '#d33' : '#333'; ctx.lineWidth = n === hovered ? 2 : 1;
      ctx.strokeRect(x, y, PLACE_W, PLACE_H);
      count++;
    }
    return count;
  }

  // Large graphs: boxes scale with the view (a few pixels when the whole graph is shown),
  // grey boxes and frames go in one path each, off-screen boxes are skipped, and only boxes
  // big enough to show a picture ask for their thumbnail.
  function drawPlacesBatched(w, h) {
    const pw = Math.max(3, Math.min(PLACE_W, PLACE_W * view.scale));
    const ph = pw * PLACE_H / PLACE_W;
    const pictures = pw >= THUMB_MIN_PX;
    const grey = new Path2D(), frames = new Path2D();
    let count = 0;
    for (const n of visible.nodes) {
      if (n.type !== 'place') continue;
      count++;
      const x = sx(n) - pw / 2, y = sy(n) - ph / 2;
      if (!onScreen(x, y, w, h, pw)) continue;
      const img = pictures ? thumbnail(n.frameId) : null;
      if (img) ctx.drawImage(img, x, y, pw, ph);
      else grey.rect(x, y, pw, ph);
      // Frames would cover boxes of a few pixels entirely.
      if (pw >= 6) frames.rect(x, y, pw, ph);
    }
    // Without frames, a darker grey keeps tiny boxes visible.
    ctx.fillStyle = pw >= 6 ? '#c9ccd2' : '#8d929b';
    ctx.fill(grey);
    ctx.strokeStyle = '#333'; ctx.lineWidth = 1;
    ctx.stroke(frames);
    if (hovered && hovered.type === 'place') {
      ctx.strokeStyle = '#d33'; ctx.lineWidth = 2;
      ctx.strokeRect(sx(hovered) - pw / 2, sy(hovered) - ph / 2, pw, ph);
    }
    return count;
  }

  function frame() {
    framePending = false;
    // One Barnes-Hut step of a large graph is about a frame's time already (and a clock
    // that only moves between frames, as a headless browser's virtual one, must not let a
    // frame run the whole layout).
    if (alpha > 0.02) { settle(12, isLarge() ? 1 : Infinity); scheduleFrame(); }
    render();
  }

  function scheduleFrame() {
    if (framePending) return;
    framePending = true;
    requestAnimationFrame(frame);
  }

  function nodeAt(px, py) {
    let best = null, bestD = 18 * 18;
    for (const n of visible.nodes) {
      const dx = sx(n) - px, dy = sy(n) - py, d = dx * dx + dy * dy;
      if (d < bestD) { best = n; bestD = d; }
    }
    return best;
  }

  // The frame preview with its boxes; `only` limits the boxes to one object.
  function drawFrame(place, only) {
    const img = thumbnail(place.frameId);
    const c = hoverCanvas.getContext('2d');
    const size = place.imageSize || [img ? img.naturalWidth : 4, img ? img.naturalHeight : 3];
    const scale = Math.min(320 / size[0], 240 / size[1]);
    hoverCanvas.width = Math.round(size[0] * scale); hoverCanvas.height = Math.round(size[1] * scale);
    c.fillStyle = '#c9ccd2'; c.fillRect(0, 0, hoverCanvas.width, hoverCanvas.height);
    if (img) c.drawImage(img, 0, 0, hoverCanvas.width, hoverCanvas.height);
    let count = 0;
    for (const l of links.values()) {
      if (l.type !== 'place-object' || (l.source !== place.id && l.target !== place.id) || !l.bbox) continue;
      const o = nodes.get(l.source === place.id ? l.target : l.source);
      if (!o || (only && o !== only)) continue;
      const b = l.bbox;
      c.strokeStyle = objectColor(o.objectId); c.lineWidth = 2;
      c.strokeRect(b[0] * scale, b[1] * scale, (b[2] - b[0]) * scale, (b[3] - b[1]) * scale);
      c.fillStyle = objectColor(o.objectId); c.font = 'bold 11px sans-serif';
      c.fillText(objectName(o), b[0] * scale + 2, b[1] * scale + 12);
      count++;
    }
    return count;
  }

  function showHover(n, ev) {
    if (!n) { hover.style.display = 'none'; return; }
    if (n.type === 'place') {
      const boxes = drawFrame(n, null);
      hoverCaption.textContent = 'frame ' + n.frameId + ' \u00b7 ' + boxes + ' objects';
    } else {
      const first = n.appearances && n.appearances[0];
      const place = first && nodes.get(placeNodeId(first.place_index));
      if (place) drawFrame(place, n);
      hoverCaption.textContent = 'object #' + n.objectId + (n.uniq ? ' (' + n.uniq.split(':')[0] + ')' : '') +
        ' \u00b7 seen in ' + (n.appearances ? n.appearances.length : 0) + ' frames';
    }
    hover.style.display = 'block';
    hover.style.left = Math.min(ev.clientX + 14, window.innerWidth - 350) + 'px';
    hover.style.top = Math.min(ev.clientY + 14, window.innerHeight - 290) + 'px';
  }

  // Zoom (wheel, about the pointer) and pan (drag) leave the fitted view; double-click
  // returns to it.
  let drag = null, dragged = false;
  canvas.addEventListener('wheel', ev => {
    ev.preventDefault();
    const r = canvas.getBoundingClientRect();
    const px = ev.clientX - r.left, py = ev.clientY - r.top;
    const v = userView || view;
    const scale = Math.max(1e-4, Math.min(64, v.scale * Math.exp(-ev.deltaY * 0.0015)));
    const k = scale / v.scale;
    userView = { scale: scale, ox: px - (px - v.ox) * k, oy: py - (py - v.oy) * k };
    scheduleFrame();
  }, { passive: false });
  canvas.addEventListener('mousedown', ev => {
    drag = { x: ev.clientX, y: ev.clientY, view: Object.assign({}, view) };
    dragged = false;
  });
  window.addEventListener('mouseup', () => { drag = null; });
  canvas.addEventListener('dblclick', () => { userView = null; scheduleFrame(); });

  canvas.addEventListener('mousemove', ev => {
    if (drag) {
      const dx = ev.clientX - drag.x, dy = ev.clientY - drag.y;
      if (Math.abs(dx) + Math.abs(dy) > 3) dragged = true;
      if (dragged) {
        userView = { scale: drag.view.scale, ox: drag.view.ox + dx, oy: drag.view.oy + dy };
        showHover(null);
        scheduleFrame();
        return;
      }
    }
    const r = canvas.getBoundingClientRect();
    const n = nodeAt(ev.clientX - r.left, ev.clientY - r.top);
    if (n !== hovered) { hovered = n; scheduleFrame(); }
    showHover(n, ev);
  });
  canvas.addEventListener('mouseleave', () => { hovered = null; showHover(null); scheduleFrame(); });
  canvas.addEventListener('click', () => {
    if (dragged) { dragged = false; return; }
    if (hovered && hovered.type === 'object') { filterObject = String(hovered.objectId); filterSelect.value = filterObject; scheduleFrame(); }
  });
  filterSelect.addEventListener('change', () => { filterObject = filterSelect.value; scheduleFrame(); });
  window.addEventListener('resize', scheduleFrame);

  document.getElementById('export-png').addEventListener('click', () => {
    render();
    canvas.toBlob(blob => {
      if (!blob) return;
      const a = document.createElement('a');
      a.href = URL.createObjectURL(blob);
      a.download = 'scene-graph-' + session + '.png';
      document.body.appendChild(a); a.click(); a.remove();
      setTimeout(() => URL.revokeObjectURL(a.href), 1000);
    }, 'image/png');
  });

  let refetchTimer = null;
  function scheduleRefetch() {
    if (refetchTimer) return;
    // A failed refetch keeps what the deltas built (e.g. the session was just deleted).
    // A large graph's refetch ranks all its edges again on the server: less often.
    refetchTimer = setTimeout(() => { refetchTimer = null; load().catch(() => {}); }, isLarge() ? 5000 : 800);
  }

  // The nodes and the first page of place edges; the next pages follow in the background.
  async function load() {
    const gen = ++generation;
    const r = await fetch(base + '/view/lod.json?limit=' + Math.min(EDGE_PAGE, EDGE_BUDGET), { cache: 'no-store' });
    if (!r.ok) throw new Error('graph: HTTP ' + r.status);
    const g = await r.json();
    if (gen !== generation) return;
    setGraph(g);
    loadMore(gen).catch(() => {});
  }

  function connectLive() {
    if (params.get('live') === '0' || !window.EventSource) return;
    const live = document.getElementById('live');
    const es = new EventSource(base + '/events');
    es.onopen = () => { live.textContent = 'live'; live.className = 'live on'; };
    es.onerror = () => {
      const closed = es.readyState === EventSource.CLOSED;
      live.textContent = closed ? 'not live' : 'reconnecting'; live.className = 'live';
      scheduleFrame();
    };
    // The stream replays stored deltas first; applying one twice changes nothing.
    es.addEventListener('delta', ev => applyDelta(JSON.parse(ev.data)));
  }

  load().then(() => {
    // A first settled picture at once, then animate what is left. A large graph is drawn
    // at once from its starting places and settles on screen.
    if (!isLarge()) settle(400, Infinity);
    render();
    scheduleFrame();
    connectLive();
  }).catch(err => {
    body.dataset.status = 'error';
    document.getElementById('counts').textContent = String(err);
  });
})();
