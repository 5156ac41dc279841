// gaze-prep collect: play each item (an episode of one camera) and keep where the pointer is on every
// frame the browser presents. A sample is [mediaTime, x, y]: requestVideoFrameCallback's presentation
// time of the frame on screen (so pauses and seeks key samples by the frame actually shown) and the
// pointer over the picture, normalised to [0, 1]. The server turns the time into a frame index.
"use strict";

const state = {
  status: "loading", // name | instruction | watching | saving | finished (also body[data-status])
  participant: null,
  plan: null,
  queue: [], // items still to record, in order
  item: null,
  samples: [],
  frame: -1, // index of the frame on screen, -1 before the first one
  mediaTime: null,
  pointer: null, // [x, y] over the picture, null when the pointer is elsewhere
  started: false,
  finished: false,
  saved: null, // the server's answer to the last submission
  error: null,
};
window.gazeCollect = state; // for a person's console and for the browser test

const $ = (id) => document.getElementById(id);
const video = () => $("video");

function show(section) {
  for (const id of ["name", "instruction", "watching", "finished"]) $(id).hidden = id !== section;
  setStatus(section);
}

function setStatus(status) {
  state.status = status;
  document.body.dataset.status = status;
}

function fail(message) {
  state.error = message;
  $("error").textContent = message;
  $("error").hidden = false;
}

function clearError() {
  state.error = null;
  $("error").hidden = true;
  $("retry").hidden = true;
}

async function begin(name) {
  clearError();
  const response = await fetch(`/api/plan?participant=${encodeURIComponent(name)}`);
  const answer = await response.json();
  if (!response.ok) return fail(answer.error);
  state.participant = name;
  state.plan = answer;
  const done = new Set(answer.done);
  state.queue = answer.items.filter((item) => !done.has(item.id));
  $("where").textContent = `${answer.dataset} · ${name} · ${answer.done.length} of ${answer.items.length} recorded`;
  next();
}

function next() {
  state.item = state.queue.shift() || null;
  if (state.item === null) return show("finished");
  const total = state.plan.items.length;
  const position = total - state.queue.length;
  $("counter").textContent = `Clip ${position} of ${total} (episode ${state.item.episode}, ${state.item.camera})`;
  $("task").textContent = state.item.task;
  show("instruction");
}

function once(target, event) {
  return new Promise((resolve) => target.addEventListener(event, resolve, { once: true }));
}

async function watch() {
  clearError();
  const item = state.item;
  const v = video();
  Object.assign(state, { samples: [], frame: -1, mediaTime: null, started: false, finished: false });
  if (document.activeElement instanceof HTMLElement) document.activeElement.blur(); // Space must not press a button
  // The element keeps the camera's aspect ratio, so its box is the picture (no letterbox to subtract).
  const scale = Math.min((window.innerWidth - 40) / item.width, (window.innerHeight - 220) / item.height, 12);
  v.style.width = `${Math.round(item.width * scale)}px`;
  v.style.height = `${Math.round(item.height * scale)}px`;
  $("overlay").hidden = false;
  $("toggle").textContent = "Pause";
  show("watching");
  v.src = item.video;
  await once(v, "loadedmetadata");
  v.requestVideoFrameCallback(onFrame);
  v.currentTime = item.start;
  await once(v, "seeked");
}

function onFrame(now, meta) {
  const item = state.item;
  const v = video();
  if (state.finished || item === null) return;
  const frame = Math.round((meta.mediaTime - item.start) * item.fps);
  if (state.started && frame >= item.length) return finish(); // the next episode of a shared file
  state.frame = frame;
  state.mediaTime = meta.mediaTime;
  $("frame").textContent = `frame ${Math.max(frame, 0) + 1} / ${item.length}`;
  if (state.started && !v.paused) record();
  v.requestVideoFrameCallback(onFrame);
}

function record() {
  const frame = state.frame;
  if (state.pointer === null || frame < 0 || frame >= state.item.length) return;
  state.samples.push([state.mediaTime, state.pointer[0], state.pointer[1]]);
}

function pointerAt(event) {
  const box = video().getBoundingClientRect();
  const clamp = (v) => Math.min(1, Math.max(0, v));
  state.pointer = [clamp((event.clientX - box.left) / box.width), clamp((event.clientY - box.top) / box.height)];
}

async function play() {
  const v = video();
  if (state.finished) return;
  // The frame already on screen when playing (re)starts: no new frame callback announces it. It is kept
  // with the pointer as it is now, when the participant asks to play; after the await below the pointer
  // may already be on its way to the next frames (a busy machine resolves play() late).
  record();
  await v.play();
  if (!state.started) {
    state.started = true;
    $("overlay").hidden = true;
  }
  $("toggle").textContent = "Pause";
}

function pause() {
  video().pause();
  $("toggle").textContent = "Play";
}

function seek(seconds) {
  const item = state.item;
  const v = video();
  if (!state.started || state.finished) return;
  const end = item.start + (item.length - 0.5) / item.fps;
  v.currentTime = Math.min(end, Math.max(item.start, v.currentTime + seconds));
}

async function finish() {
  if (state.finished) return;
  state.finished = true;
  video().pause();
  setStatus("saving");
  const body = { participant: state.participant, item: state.item.id, samples: state.samples };
  let answer;
  try {
    const response = await fetch("/api/samples", {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify(body),
    });
    answer = await response.json();
    if (!response.ok) throw new Error(answer.error || `the server answered ${response.status}`);
  } catch (error) {
    setStatus("watching");
    fail(`Not saved: ${error.message}`);
    $("retry").hidden = false;
    return;
  }
  state.saved = answer;
  $("where").textContent = `${state.plan.dataset} · ${state.participant} · ${answer.done.length} of ${state.plan.items.length} recorded`;
  next();
}

document.addEventListener("DOMContentLoaded", () => {
  const v = video();
  $("name-form").addEventListener("submit", (event) => {
    event.preventDefault();
    begin($("participant").value.trim());
  });
  $("watch").addEventListener("click", watch);
  $("retry").addEventListener("click", watch);
  for (const kind of ["pointermove", "pointerdown", "pointerenter"]) v.addEventListener(kind, pointerAt);
  for (const kind of ["pointerleave", "pointercancel"]) v.addEventListener(kind, () => (state.pointer = null));
  v.addEventListener("click", () => (v.paused ? play() : pause()));
  v.addEventListener("ended", finish); // the episode is the last one in its file
  v.addEventListener("timeupdate", () => {
    const item = state.item;
    if (state.started && item && v.currentTime >= item.start + item.length / item.fps + 0.5 / item.fps) finish();
  });
  $("toggle").addEventListener("click", () => (v.paused ? play() : pause()));
  $("back").addEventListener("click", () => seek(-1));
  document.addEventListener("keydown", (event) => {
    if (state.status !== "watching" || !state.started) return;
    if (event.code === "Space") {
      event.preventDefault();
      v.paused ? play() : pause();
    } else if (event.code === "ArrowLeft") {
      seek(-1);
    } else if (event.code === "ArrowRight") {
      seek(1);
    }
  });
  show("name");
});
