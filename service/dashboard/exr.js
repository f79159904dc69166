// Reading the API's OpenEXR outputs in the browser (error.exr): scanline files with NONE, ZIPS or
// ZIP compression and HALF or FLOAT channels, which is what service/images.py writes. Browsers
// cannot show EXR, and the error map's values span decades, so it is drawn on a canvas on a log
// scale (viridis, as service/images.py draws count maps).
"use strict";

const Exr = (() => {
  const LINES = {0: 1, 2: 1, 3: 16};  // scanlines per chunk, by compression

  function cstring(bytes, pos) {
    let end = pos;
    while (bytes[end] !== 0) end++;
    return [new TextDecoder().decode(bytes.subarray(pos, end)), end + 1];
  }

  function header(view, bytes) {
    if (view.getUint32(0, true) !== 20000630) throw new Error("not an OpenEXR file");
    let pos = 8;
    const attrs = {};
    for (;;) {
      let name, type;
      [name, pos] = cstring(bytes, pos);
      if (!name) break;
      [type, pos] = cstring(bytes, pos);
      const size = view.getInt32(pos, true);
      attrs[name] = {type, at: pos + 4, size};
      pos += 4 + size;
    }
    const channels = [];
    for (let p = attrs.channels.at; bytes[p] !== 0;) {
      let name;
      [name, p] = cstring(bytes, p);
      channels.push({name, type: view.getInt32(p, true)});
      p += 16;
    }
    const w = attrs.dataWindow.at;
    return {
      pos, channels, compression: bytes[attrs.compression.at],
      width: view.getInt32(w + 8, true) - view.getInt32(w, true) + 1,
      height: view.getInt32(w + 12, true) - view.getInt32(w + 4, true) + 1,
      yMin: view.getInt32(w + 4, true),
    };
  }

  async function inflate(bytes) {  // zlib stream (RFC 1950), as EXR's ZIP compression stores it
    const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("deflate"));
    return new Uint8Array(await new Response(stream).arrayBuffer());
  }

  function unpredict(t) {  // undo EXR's byte delta predictor, then its two-halves interleave
    for (let i = 1; i < t.length; i++) t[i] = (t[i - 1] + t[i] - 128) & 0xff;
    const out = new Uint8Array(t.length), half = (t.length + 1) >> 1;
    for (let i = 0; i < t.length; i++) out[i] = (i & 1) ? t[half + (i >> 1)] : t[i >> 1];
    return out;
  }

  function halfToFloat(h) {
    const s = (h & 0x8000) ? -1 : 1, e = (h >> 10) & 0x1f, f = h & 0x3ff;
    if (e === 0) return s * f * 2 ** -24;
    if (e === 31) return f ? NaN : s * Infinity;
    return s * (1 + f / 1024) * 2 ** (e - 15);
  }

  // Decode one channel ("R" by default) of an EXR file to {width, height, data: Float64Array}.
  async function decode(buffer, want = "R") {
    const bytes = new Uint8Array(buffer), view = new DataView(buffer);
    const h = header(view, bytes);
    const lines = LINES[h.compression];
    if (!lines) throw new Error(`EXR compression ${h.compression} is not supported here`);
    const sizes = h.channels.map((c) => (c.type === 1 ? 2 : 4));
    const lineBytes = sizes.reduce((a, s) => a + s * h.width, 0);
    const ci = h.channels.findIndex((c) => c.name === want);
    if (ci < 0) throw new Error(`EXR has no channel ${want}`);
    const offsetInLine = sizes.slice(0, ci).reduce((a, s) => a + s * h.width, 0);
    const data = new Float64Array(h.width * h.height);
    const chunks = Math.ceil(h.height / lines);
    for (let c = 0; c < chunks; c++) {
      const at = Number(view.getBigUint64(h.pos + 8 * c, true));
      const y0 = view.getInt32(at, true) - h.yMin, size = view.getInt32(at + 4, true);
      const n = Math.min(lines, h.height - y0);
      let block = bytes.subarray(at + 8, at + 8 + size);
      if (size < n * lineBytes) block = unpredict(await inflate(block));
      const bv = new DataView(block.buffer, block.byteOffset, block.byteLength);
      for (let y = 0; y < n; y++) {
        for (let x = 0; x < h.width; x++) {
          const p = y * lineBytes + offsetInLine + x * sizes[ci];
          data[(y0 + y) * h.width + x] = sizes[ci] === 2 ? halfToFloat(bv.getUint16(p, true))
                                                         : bv.getFloat32(p, true);
        }
      }
    }
    return {width: h.width, height: h.height, data};
  }

  const VIRIDIS = [[0.267, 0.005, 0.329], [0.279, 0.175, 0.483], [0.230, 0.322, 0.546],
    [0.173, 0.449, 0.558], [0.128, 0.567, 0.551], [0.158, 0.684, 0.502], [0.369, 0.789, 0.383],
    [0.678, 0.864, 0.190], [0.993, 0.906, 0.144]];

  function viridis(t) {
    const x = Math.min(Math.max(t, 0), 1) * (VIRIDIS.length - 1), i = Math.min(Math.floor(x), VIRIDIS.length - 2);
    return VIRIDIS[i].map((a, k) => Math.round(255 * (a + (x - i) * (VIRIDIS[i + 1][k] - a))));
  }

  // Draw positive values on a log scale (min dark, max yellow; <= 0 or NaN black). Returns [min, max].
  function drawLogMap(canvas, map) {
    canvas.width = map.width;
    canvas.height = map.height;
    const ctx = canvas.getContext("2d"), img = ctx.createImageData(map.width, map.height);
    let lo = Infinity, hi = 0;
    for (const v of map.data) if (v > 0 && isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    const span = Math.log(hi) - Math.log(lo);
    map.data.forEach((v, i) => {
      const rgb = v > 0 && isFinite(v) ? viridis(span > 0 ? (Math.log(v) - Math.log(lo)) / span : 0.5) : [0, 0, 0];
      img.data.set([...rgb, 255], 4 * i);
    });
    ctx.putImageData(img, 0, 0);
    return [lo, hi];
  }

  return {decode, drawLogMap};
})();
