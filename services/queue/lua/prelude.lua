-- Shared by every job script (loaded in front of each one). Every key a script touches is
-- one of the KEYS below, and they all carry the job's {hash tag}: one slot per job, so the
-- scripts run on Redis Cluster. Effects outside the job's slot (events, metrics, the
-- dispatch index, the doorbell, worker counters) are returned in `fx` for the client to
-- apply; they are wake-ups and counters that the scheduler's tick repairs if lost.
local KJ, KT, KQ, KL = KEYS[1], KEYS[2], KEYS[3], KEYS[4]  -- job, tasks, queue, leases
local KDB, KDU, KWF = KEYS[5], KEYS[6], KEYS[7]           -- done:b, done:u, wfail
local KC = KEYS[8]                                         -- claims (last one per consumer)
local TERMINAL = {done = true, failed = true, canceled = true}
local fx = {ev = {}, m = {}, w = {}}
local JOB = string.match(KJ, '{(.*)}')

local function now_ms()
  local t = redis.call('TIME')
  return tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
end
local function fstr(ms) return string.format('%.6f', ms / 1000) end
local function emit(ev) ev.job = JOB; fx.ev[#fx.ev + 1] = ev end
local function metric(name, v) fx.m[name] = (fx.m[name] or 0) + (v or 1) end
local function reply(r, extra)
  local out = extra or {}
  out.r, out.fx = r, fx
  return cjson.encode(out)
end

-- ask the client to (re)list the job in the dispatch index, ordered by priority and age
local function want_ready()
  local f = redis.call('HMGET', KJ, 'priority', 'created_at')
  fx.ready, fx.priority, fx.created_at = 'add', f[1] or '5', f[2] or '0'
end

-- a task is a JSON record in the tasks hash (field = tid)
local function get_task(tid)
  local v = redis.call('HGET', KT, tid)
  if not v then return nil end
  return cjson.decode(v)
end
local function put_task(tid, t) redis.call('HSET', KT, tid, cjson.encode(t)) end

-- queue a task (at the end, or first): a fresh entry number, so any older queue entry
-- for it is stale
local function push(tid, t, first)
  t.entry = (t.entry or 0) + 1
  t.state = 'queued'
  put_task(tid, t)
  redis.call(first and 'LPUSH' or 'RPUSH', KQ, tid .. '|' .. t.entry)
  redis.call('HINCRBY', KJ, 'queued', 1)
  fx.ring = 1
  want_ready()
end

local function rpush_all(list)
  for i = 1, #list, 1000 do
    redis.call('RPUSH', KQ, unpack(list, i, math.min(i + 999, #list)))
  end
end

-- drop queued tasks of one kind ('' = all); keep_one keeps the first of them queued.
-- Stale queue entries (a task queued again since, or no longer queued) go too.
local function purge(kind, keep_one)
  local n, nu, kept, keep = 0, 0, not keep_one, {}
  for _, e in ipairs(redis.call('LRANGE', KQ, 0, -1)) do
    local tid, entry = string.match(e, '^(.-)|(%d+)$')
    local t = tid and get_task(tid)
    if t and t.state == 'queued' and tostring(t.entry) == entry then
      if kind ~= '' and string.sub(tid, 1, 1) ~= kind then
        keep[#keep + 1] = e
      elseif not kept then
        kept = true
        keep[#keep + 1] = e
      else
        t.state = 'dropped'; put_task(tid, t)
        n = n + 1
        if string.sub(tid, 1, 1) == 'u' then nu = nu + 1 end
      end
    end
  end
  redis.call('DEL', KQ)
  rpush_all(keep)
  if n > 0 then redis.call('HINCRBY', KJ, 'queued', -n) end
  if nu > 0 then redis.call('HINCRBY', KJ, 'units_dropped', nu) end
  return n
end

local function set_terminal(state, err)
  redis.call('HSET', KJ, 'state', state, 'finished_at', fstr(now_ms()))
  if err then redis.call('HSET', KJ, 'error', err) end
  purge('', false)
  fx.terminal = state
  emit({type = 'state', state = state})
end

-- The fencing check of complete, fail and release: the caller's attempt must be the
-- task's current, running attempt. Returns the job state and task, or an outcome.
local function fence(tid, attempt)
  local jst = redis.call('HGET', KJ, 'state')
  local t = get_task(tid)
  if (not jst) or (not t) then return nil, nil, 'CANCELED' end
  if t.attempt ~= attempt then return nil, t, 'STALE' end
  if t.state ~= 'running' then return nil, t, 'NOT_RUNNING' end
  return jst, t, nil
end

-- The server told `worker` that its attempt is superseded (a late heartbeat, result,
-- failure or hand-back): counted per worker, so an operator (and the multi-host test) can
-- see that a cut-off host learned it; `report` also counts it farm-wide.
local function fenced(worker, report)
  if worker and worker ~= '' then fx.w[worker] = {fenced = 1} end
  if report then metric('stale_rejected') end
end

-- The end of a running attempt: its lease goes; in a finished job the task is dropped.
local function end_attempt(tid, t, jst)
  redis.call('ZREM', KL, tid)
  redis.call('HINCRBY', KJ, 'running', -1)
  if TERMINAL[jst] then
    t.state = 'dropped'; put_task(tid, t)
    return false
  end
  return true
end

local function fail_task(tid, t, err, fatal, max_att)
  t.failures = (t.failures or 0) + 1
  t.error = err
  emit({type = 'task_failed', tid = tid, error = err})
  if fatal or t.failures >= max_att then
    t.state = 'failed'; put_task(tid, t)
    local msg = err
    if not fatal then
      msg = 'task ' .. tid .. ' failed ' .. t.failures .. ' times; last error: ' .. err
    end
    set_terminal('failed', msg)
    return 'JOB_FAILED'
  end
  return nil
end
