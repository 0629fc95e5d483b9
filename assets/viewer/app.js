// msg-server scene-graph viewer: vanilla JS, one canvas, no dependencies.
// Data: GET <session>/view/graph.json (node-link + image sizes), live deltas from
// GET <session>/events (SSE), previews from GET <session>/frames/<id>/thumbnail.
// After every render <body> carries data-rendered-nodes / data-rendered-edges (what was
// drawn, after the object filter), which the headless-browser test reads.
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
    links.set(key, Object.assign(links.get(key) || {}, fields, { key: key }));
  }

  // Replaces the graph with the server's, keeping the positions of nodes already placed.
  function setGraph(g) {
    const seen = new Set();
    // Places first: objects are positioned next to them.
    const ordered = g.nodes.filter(n => n.type === 'place').concat(g.nodes.filter(n => n.type !== 'place'));
    for (const n of ordered) {
      seen.add(n.id);
      upsertNode(n.type === 'place'
        ? { id: n.id, type: 'place', index: n.index, frameId: n.frame_id, imageSize: n.image_size || null }
        : { id: n.id, type: 'object', objectId: n.object_id, label: n.label, uniq: n.uniq, appearances: n.appearances || [] });
    }
    for (const id of Array.from(nodes.keys())) if (!seen.has(id)) nodes.delete(id);
    links.clear();
    for (const l of g.links) {
      upsertLink({ source: l.source, target: l.target, type: l.type, similarity: l.similarity, bbox: l.bbox || null });
    }
    refreshFilterOptions();
  }

  // A live delta: adds what it names at once; labels and boxes come with the next full fetch.
  function applyDelta(d) {
    const pid = placeNodeId(d.place_index);
    upsertNode({ id: pid, type: 'place', index: d.place_index, frameId: d.frame_id });
    for (const e of d.place_edges || []) {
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
    for (const l of links.values()) {
      const s = nodes.get(l.source), t = nodes.get(l.target);
      if (!s || !t) continue;
      const dx = t.x - s.x, dy = t.y - s.y;
      const d = Math.sqrt(dx * dx + dy * dy) || 1;
      const rest = l.type === 'place-place' ? REST_PP : REST_PO;
      const f = SPRING * a * (d - rest) / d;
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

  // Runs the layout for up to `ms` milliseconds, cooling as it goes.
  function settle(ms) {
    const until = performance.now() + ms;
    while (alpha > 0.02 && performance.now() < until) { tick(alpha); alpha *= 0.985; }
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
    fitView(visible.nodes, w, h);
    let edges = 0, drawn = 0;
    for (const l of visible.links) {
      const s = nodes.get(l.source), t = nodes.get(l.target);
      if (!s || !t) continue;
      if (l.type === 'place-place') {
        ctx.strokeStyle = 'rgba(60,60,60,' + (0.12 + 0.5 * Math.max(0, Math.min(1, l.similarity || 0))).toFixed(3) + ')';
        ctx.lineWidth = 1;
      } else {
        ctx.strokeStyle = objectColor((s.type === 'object' ? s : t).objectId);
        ctx.globalAlpha = 0.45;
        ctx.lineWidth = 1;
      }
      ctx.beginPath(); ctx.moveTo(sx(s), sy(s)); ctx.lineTo(sx(t), sy(t)); ctx.stroke();
      ctx.globalAlpha = 1;
      edges++;
    }
    for (const n of visible.nodes) {
      if (n.type !== 'object') continue;
      ctx.fillStyle = objectColor(n.objectId);
      ctx.beginPath(); ctx.arc(sx(n), sy(n), OBJECT_R, 0, 2 * Math.PI); ctx.fill();
      ctx.fillStyle = '#222'; ctx.font = '10px sans-serif';
      ctx.fillText(objectName(n), sx(n) + OBJECT_R + 1, sy(n) + 3);
      drawn++;
    }
    for (const n of visible.nodes) {
      if (n.type !== 'place') continue;
      const x = sx(n) - PLACE_W / 2, y = sy(n) - PLACE_H / 2;
      const img = thumbnail(n.frameId);
      if (img) ctx.drawImage(img, x, y, PLACE_W, PLACE_H);
      else { ctx.fillStyle = '#c9ccd2'; ctx.fillRect(x, y, PLACE_W, PLACE_H); }
      ctx.strokeStyle = n === hovered ? '#d33' : '#333'; ctx.lineWidth = n === hovered ? 2 : 1;
      ctx.strokeRect(x, y, PLACE_W, PLACE_H);
      drawn++;
    }
    const places = visible.nodes.filter(n => n.type === 'place').length;
    document.getElementById('counts').textContent =
      places + ' places, ' + (drawn - places) + ' objects, ' + edges + ' edges' + (filterObject !== '' ? ' (object #' + filterObject + ')' : '');
    body.dataset.renderedNodes = String(drawn);
    body.dataset.renderedEdges = String(edges);
    body.dataset.status = 'ready';
  }

  function frame() {
    framePending = false;
    if (alpha > 0.02) { settle(12); scheduleFrame(); }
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

  canvas.addEventListener('mousemove', ev => {
    const r = canvas.getBoundingClientRect();
    const n = nodeAt(ev.clientX - r.left, ev.clientY - r.top);
    if (n !== hovered) { hovered = n; scheduleFrame(); }
    showHover(n, ev);
  });
  canvas.addEventListener('mouseleave', () => { hovered = null; showHover(null); scheduleFrame(); });
  canvas.addEventListener('click', () => {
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
    refetchTimer = setTimeout(() => { refetchTimer = null; load().catch(() => {}); }, 800);
  }

  async function load() {
    const r = await fetch(base + '/view/graph.json', { cache: 'no-store' });
    if (!r.ok) throw new Error('graph: HTTP ' + r.status);
    setGraph(await r.json());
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
    // A first settled picture at once, then animate what is left.
    settle(400);
    render();
    scheduleFrame();
    connectLive();
  }).catch(err => {
    body.dataset.status = 'error';
    document.getElementById('counts').textContent = String(err);
  });
})();
