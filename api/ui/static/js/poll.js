// Calm polling: one request chain per view at a fixed interval, paused while the tab is hidden.

export function pollInterval() {
  const q = Number(new URLSearchParams(location.search).get("poll"));
  return Number.isFinite(q) && q >= 250 ? Math.min(q, 60_000) : 2000;
}

export class Poller {
  constructor(fn, ms = pollInterval()) {
    this.fn = fn;
    this.ms = ms;
    this.timer = null;
    this.stopped = true;
    this.busy = false;
    this.again = false;
    this.onVisible = () => {
      if (!document.hidden && !this.stopped && this.timer === null && !this.busy) this.tick();
    };
  }

  start() {
    this.stopped = false;
    document.addEventListener("visibilitychange", this.onVisible);
    this.tick();
    return this;
  }

  async tick() {
    this.timer = null;
    if (this.stopped || document.hidden) return; // onVisible resumes
    if (this.busy) {
      this.again = true;
      return;
    }
    this.busy = true;
    try {
      await this.fn();
    } catch (e) {
      console.warn("poll failed", e);
    } finally {
      this.busy = false;
    }
    if (this.again) {
      this.again = false;
      this.tick();
    } else if (!this.stopped) {
      this.timer = setTimeout(() => this.tick(), this.ms);
    }
  }

  /** Run now (after an action of ours) instead of waiting for the next tick. */
  now() {
    if (this.stopped) return;
    clearTimeout(this.timer);
    this.tick();
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    this.timer = null;
    document.removeEventListener("visibilitychange", this.onVisible);
  }
}
