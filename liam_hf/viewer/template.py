"""The HTML, CSS and JavaScript of the viewer's pages (no network: everything inline).

`EPISODE_PAGE` and `INDEX_PAGE` are `string.Template`s filled by `liam_hf.viewer.page`; the episode's data
travels as JSON in ``<script type="application/json" id="episode-data">`` and the script below draws each
step from it (frames as JPEG data URIs, maps decoded from their zero-run code and painted on a canvas).
The script never uses ``$``, which `string.Template` would read as a placeholder.
"""

from __future__ import annotations

from string import Template

CSS = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 12px 18px; color: #222; background: #fafafa; }
h1 { font-size: 18px; margin: 0 0 4px; } .meta { color: #555; margin-bottom: 8px; }
a { color: #1a5fb4; } table { border-collapse: collapse; }
td, th { padding: 2px 8px; border-bottom: 1px solid #ddd; text-align: left; }
.panels { display: flex; gap: 16px; flex-wrap: wrap; align-items: flex-start; }
.panel { background: #fff; border: 1px solid #ddd; border-radius: 6px; padding: 8px; }
#frame, #noframe { width: 300px; height: 300px; display: block; }
#noframe { display: none; background: #dedee2; color: #5a5a64; text-align: center; line-height: 300px; }
#map { width: 240px; height: 240px; image-rendering: pixelated; display: block; }
.channels label { display: block; font-size: 12px; } .sw { display: inline-block; width: 10px; height: 10px; }
#instr li.current { background: #fff3b0; font-weight: 600; } #instr { max-width: 520px; }
.goal { font-weight: 600; } .step { font-size: 16px; font-weight: 600; }
.bar { display: inline-block; height: 9px; background: #4a86e8; vertical-align: middle; }
.wrong { color: #c01c28; } .right { color: #26a269; }
.controls { margin: 10px 0 4px; display: flex; gap: 8px; align-items: center; }
#slider { width: 100%; max-width: 900px; }
#strip { display: flex; height: 14px; max-width: 900px; border: 1px solid #ccc; cursor: pointer; }
#strip span { flex: 1; }
#strip .ok, .sw.ok { background: #8fd19e; } #strip .bad, .sw.bad { background: #e66; }
#strip .objbad, .sw.objbad { background: #f0b050; } #strip .none, .sw.none { background: #ddd; }
#strip .cur { outline: 2px solid #000; }
.legend span { margin-right: 10px; font-size: 12px; } tr.cur { background: #fff3b0; }
"""

JS = r"""
(function () {
  const D = JSON.parse(document.getElementById('episode-data').textContent);
  const n = D.actions.length, M = D.maps, R = M.shape[2], C = M.shape[1], S = C * R * R;
  const maps = decodeMaps(M.data, M.shape[0] * S);
  const el = (id) => document.getElementById(id);
  const slider = el('slider'), canvas = el('map'), ctx = canvas.getContext('2d');
  const cells = el('strip').children, rows = el('steps').tBodies[0].rows;
  const subgoals = el('instr').querySelectorAll('li[data-subgoal]');
  const boxes = document.querySelectorAll('.channels input');
  const small = document.createElement('canvas'); small.width = R; small.height = R;
  let step = 0, timer = null;

  function decodeMaps(b64, size) {
    const bin = atob(b64), src = new Uint8Array(bin.length);
    for (let k = 0; k < bin.length; k++) src[k] = bin.charCodeAt(k);
    const out = new Uint8Array(size);
    let i = 0, o = 0;
    const varint = () => {
      let v = 0, s = 1, b;
      do { b = src[i++]; v += (b & 127) * s; s *= 128; } while (b & 128);
      return v;
    };
    while (i < src.length) {
      o += varint(); const len = varint();
      out.set(src.subarray(i, i + len), o); i += len; o += len;
    }
    for (let k = S; k < size; k++) out[k] = (out[k] + out[k - S]) & 255;
    return out;
  }

  function drawMap(t) {
    const img = small.getContext('2d').createImageData(R, R), px = img.data, base = t * S;
    const on = new Set(); boxes.forEach((b) => { if (b.checked) on.add(+b.value); });
    for (let k = 0; k < R * R; k++) {
      let r = 255, g = 255, b = 255;
      for (const c of M.order) {
        if (!on.has(c)) continue;
        const a = maps[base + c * R * R + k] / 255, col = M.colors[c];
        r = r * (1 - a) + col[0] * a; g = g * (1 - a) + col[1] * a; b = b * (1 - a) + col[2] * a;
      }
      px[4 * k] = r; px[4 * k + 1] = g; px[4 * k + 2] = b; px[4 * k + 3] = 255;
    }
    small.getContext('2d').putImageData(img, 0, 0);
    const sc = canvas.width / R, p = D.poses[t], h = p[2] * Math.PI / 180, fx = Math.cos(h), fy = Math.sin(h);
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(small, 0, 0, canvas.width, canvas.height);
    const cx = p[1] * sc, cy = p[0] * sc, tip = M.agent[0], back = M.agent[1], half = M.agent[2];
    ctx.fillStyle = '#0a0a0a'; ctx.beginPath();
    ctx.moveTo(cx + fx * tip, cy + fy * tip);
    ctx.lineTo(cx - fx * back - fy * half, cy - fy * back + fx * half);
    ctx.lineTo(cx - fx * back + fy * half, cy - fy * back - fx * half);
    ctx.closePath(); ctx.fill();
  }

  const fmt = (a, o) => a + (o && o !== 'NoObject' ? ' (' + o + ')' : '');
  function topList(top) {
    return top.map((e) => '<div><span class="bar" style="width:' + Math.round(80 * e[1]) + 'px"></span> ' +
      e[0] + ' ' + (100 * e[1]).toFixed(1) + '%</div>').join('');
  }

  function show(t) {
    step = Math.max(0, Math.min(n - 1, t));
    slider.value = step; slider.setAttribute('value', step); document.body.dataset.step = step;
    el('stepno').textContent = 'step ' + step + ' / ' + (n - 1);
    if (D.frames.length) { el('frame').src = D.frames[step]; }
    drawMap(step);
    subgoals.forEach((li) => li.classList.toggle('current', +li.dataset.subgoal === D.high_idx[step]));
    const failed = D.failures[String(step)];
    el('truelabel').textContent = D.action_label;
    el('true').textContent =
      fmt(D.actions[step], D.objects[step]) + (failed ? ' (failed: ' + failed + ')' : '');
    el('true').className = failed ? 'wrong' : '';
    const P = D.prediction, has = P && step < P.actions.length;
    el('pred').textContent =
      has ? fmt(P.actions[step], P.objects[step]) : (P ? 'not predicted (past the cap)' : 'no predictions');
    el('pred').className = has ? (P.actions[step] === D.actions[step] ? 'right' : 'wrong') : '';
    el('top3').innerHTML = has ? topList(P.action_top3[step]) : '';
    el('progress').textContent = has ?
      (100 * P.progress[step]).toFixed(1) + '% (true ' + (100 * (step + 1) / n).toFixed(1) + '%)' : '-';
    el('pose').textContent =
      'heading ' + D.poses[step][2].toFixed(0) + ', horizon ' + D.poses[step][3].toFixed(0);
    for (let k = 0; k < cells.length; k++) {
      cells[k].classList.toggle('cur', k === step); rows[k].classList.toggle('cur', k === step);
    }
  }

  function play() {
    if (timer) { clearInterval(timer); timer = null; el('play').textContent = 'play'; return; }
    if (step >= n - 1) show(0);
    el('play').textContent = 'pause';
    timer = setInterval(() => { if (step >= n - 1) play(); else show(step + 1); }, 1000 / D.fps);
  }

  slider.max = n - 1;
  slider.addEventListener('input', () => show(+slider.value));
  el('prev').onclick = () => show(step - 1); el('next').onclick = () => show(step + 1);
  el('play').onclick = play;
  el('strip').addEventListener('click', (e) => { if (e.target.dataset.step) show(+e.target.dataset.step); });
  boxes.forEach((b) => b.addEventListener('change', () => drawMap(step)));
  document.addEventListener('keydown', (e) => {
    if (e.key === 'ArrowRight') show(step + 1); else if (e.key === 'ArrowLeft') show(step - 1);
    else if (e.key === ' ') play(); else return;
    e.preventDefault();
  });
  if (!D.frames.length) { el('frame').style.display = 'none'; el('noframe').style.display = 'block'; }
  show(0);
  window.liamViewer = { show: show, maps: maps, step: () => step, playing: () => timer !== null };
  document.body.dataset.readyMs = performance.now().toFixed(1);  // since navigation start
  document.body.dataset.ready = '1';
})();
"""

EPISODE_PAGE = Template("""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta http-equiv="Content-Security-Policy"
  content="default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'">
<title>$title</title><style>$css</style></head>
<body data-step="0">
<p><a href="index.html">all episodes</a></p>
<h1>$title</h1>
<div class="meta">$meta</div>
<div class="panels">
  <div class="panel"><img id="frame" alt="frame"><div id="noframe">no frame</div></div>
  <div class="panel"><canvas id="map" width="240" height="240"></canvas><div id="pose"></div></div>
  <div class="panel channels"><b>map channels</b>$channels</div>
  <div class="panel" id="instr"><div class="goal">$goal</div><ol start="0">$instructions</ol></div>
</div>
<div class="controls"><button id="prev">&larr;</button><button id="play">play</button>
<button id="next">&rarr;</button><span class="step" id="stepno"></span>
<span>(keys: left / right, space plays)</span></div>
<input type="range" id="slider" min="0" max="$last" value="0" step="1" aria-label="step">
<div id="strip" title="prediction vs truth per step">$strip</div>
<div class="legend"><span><i class="sw ok"></i> predicted = true (rollout: action done)</span>
<span><i class="sw bad"></i> action differs (rollout: action failed)</span>
<span><i class="sw objbad"></i> object differs</span><span><i class="sw none"></i> no prediction</span></div>
<div class="panels"><div class="panel"><table>
<tr><th id="truelabel">true action</th><td id="true"></td></tr>
<tr><th>predicted</th><td id="pred"></td></tr>
<tr><th>top 3</th><td id="top3"></td></tr>
<tr><th>progress</th><td id="progress"></td></tr></table></div></div>
<details><summary>all steps</summary><table id="steps"><thead><tr><th>step</th><th>sub-goal</th>
<th>true action</th><th>true object</th><th>predicted action</th><th>predicted object</th><th>p</th>
<th>progress</th></tr></thead><tbody>$rows</tbody></table></details>
<script type="application/json" id="episode-data">$data</script>
<script>$js</script>
</body></html>
""")

INDEX_PAGE = Template("""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>$title</title><style>$css</style></head>
<body><h1>$title</h1><div class="meta">$meta</div>
<table><thead><tr><th>episode</th><th>split</th><th>task type</th><th>steps</th><th>$score_header</th>
</tr></thead><tbody>$rows</tbody></table></body></html>
""")
