"""Lua scripts of the Redis backend. Each runs atomically, so every multi-key change (claim,
fencing check + accept, retry, cancel) is all-or-nothing.

Every script gets ``ARGV[1]`` = namespace and ``ARGV[2]`` = events MAXLEN and builds key
names as documented in :mod:`mltfarm.services.redis_keys`. Task streams and the doorbell
come in as KEYS (claim). Time comes from the server (``TIME``), so worker clocks don't matter.
"""

PRELUDE = r"""
local ns = ARGV[1]
local MAXLEN = ARGV[2]
local function K_job(j) return ns .. ':job:' .. j end
local function K_task(j, t) return ns .. ':job:' .. j .. ':task:' .. t end
local function K_lease(j, t) return ns .. ':job:' .. j .. ':lease:' .. t end
local function now()
  local t = redis.call('TIME')
  return tonumber(t[1]) + tonumber(t[2]) / 1e6
end
local function fstr(x) return string.format('%.6f', x) end
local TERMINAL = {done = true, failed = true, canceled = true}
local function emit(...)
  redis.call('XADD', ns .. ':events', 'MAXLEN', '~', MAXLEN, '*', ...)
end
local function ring()
  redis.call('XADD', ns .. ':doorbell', 'MAXLEN', '~', 1000, '*', 'r', '1')
end
local function drop_entry(stream, eid)
  if stream and eid and stream ~= '' and eid ~= '' then
    redis.call('XACK', stream, 'workers', eid)
    redis.call('XDEL', stream, eid)
  end
end
local function push_entry(j, tid, tk)
  local stream = redis.call('HGET', tk, 'stream')
  local eid = redis.call('XADD', stream, '*', 'job', j, 'tid', tid)
  redis.call('HSET', tk, 'entry', eid, 'state', 'queued')
  return eid
end
local function each_task(j, fn)
  local jk = K_job(j)
  local nb = tonumber(redis.call('HGET', jk, 'n_bootstrap') or '0')
  local nu = tonumber(redis.call('HGET', jk, 'n_units') or '0')
  for i = 0, nb - 1 do fn('b' .. i) end
  if nb > 0 then fn('n0') end
  for i = 0, nu - 1 do fn('u' .. i) end
end
-- drop queued tasks of one kind ('' = all kinds); keep_one keeps the first queued one
local function purge(j, kind, keep_one)
  local n = 0
  local nu = 0
  local kept = not keep_one
  each_task(j, function(tid)
    if kind ~= '' and string.sub(tid, 1, 1) ~= kind then return end
    local tk = K_task(j, tid)
    local t = redis.call('HMGET', tk, 'state', 'stream', 'entry')
    if t[1] == 'queued' then
      if not kept then kept = true; return end
      drop_entry(t[2], t[3])
      redis.call('HSET', tk, 'state', 'dropped')
      n = n + 1
      if string.sub(tid, 1, 1) == 'u' then nu = nu + 1 end
    end
  end)
  if nu > 0 then redis.call('HINCRBY', K_job(j), 'units_dropped', nu) end
  return n
end
local function set_terminal(j, state, err)
  local jk = K_job(j)
  redis.call('HSET', jk, 'state', state, 'finished_at', fstr(now()))
  if err then redis.call('HSET', jk, 'error', err) end
  redis.call('SREM', ns .. ':jobs:active', j)
  purge(j, '', false)
  emit('type', 'state', 'job', j, 'state', state)
end
"""

CLAIM = (
    PRELUDE
    + r"""
local consumer, worker = ARGV[3], ARGV[4]
local lease_ms = tonumber(ARGV[5])
local reclaim = ARGV[6] == '1'
local max_att = tonumber(ARGV[7])
local ban_after = tonumber(ARGV[8])
local nstreams = #KEYS - 1

local function try(stream, eid, f, reclaimed)
  local j, tid
  for i = 1, #f, 2 do
    if f[i] == 'job' then j = f[i + 1] elseif f[i] == 'tid' then tid = f[i + 1] end
  end
  if not j or not tid then drop_entry(stream, eid); return nil end
  local jk, tk = K_job(j), K_task(j, tid)
  local jst = redis.call('HGET', jk, 'state')
  local t = redis.call('HMGET', tk, 'state', 'entry', 'worker')
  local tst, tentry, prev = t[1], t[2], t[3]
  if (not jst) or (not tst) or tentry ~= eid then drop_entry(stream, eid); return nil end
  if tst == 'running' then
    if not reclaimed then return nil end
    if redis.call('EXISTS', K_lease(j, tid)) == 1 then return nil end
    redis.call('HINCRBY', jk, 'running', -1)
    redis.call('HINCRBY', ns .. ':metrics', 'leases_expired', 1)
    if TERMINAL[jst] then
      redis.call('HSET', tk, 'state', 'dropped'); drop_entry(stream, eid); return nil
    end
    local fails = redis.call('HINCRBY', tk, 'failures', 1)
    if prev then redis.call('HINCRBY', jk .. ':wfail', prev, 1) end
    local err = 'lease expired: worker ' .. tostring(prev) .. ' stopped renewing it'
    redis.call('HSET', tk, 'state', 'queued', 'error', err)
    emit('type', 'task_failed', 'job', j, 'tid', tid, 'error', err)
    if fails >= max_att then
      redis.call('HSET', tk, 'state', 'failed')
      drop_entry(stream, eid)
      set_terminal(j, 'failed',
                   'task ' .. tid .. ' failed ' .. fails .. ' times; last error: ' .. err)
      return nil
    end
    tst = 'queued'
  end
  if tst ~= 'queued' or TERMINAL[jst] then
    if tst == 'queued' then redis.call('HSET', tk, 'state', 'dropped') end
    drop_entry(stream, eid); return nil
  end
  local wf = tonumber(redis.call('HGET', jk .. ':wfail', worker) or '0')
  if wf >= ban_after then
    drop_entry(stream, eid)
    return 'BANNED', push_entry(j, tid, tk)
  end
  local attempt = redis.call('HINCRBY', tk, 'attempt', 1)
  local tnow = now()
  redis.call('HSET', tk, 'state', 'running', 'worker', worker, 'consumer', consumer,
             'claimed_at', fstr(tnow))
  redis.call('SET', K_lease(j, tid), consumer .. '|' .. attempt, 'PX', lease_ms)
  redis.call('HINCRBY', jk, 'running', 1)
  return {j, tid, tostring(attempt), eid, stream}
end

if reclaim then
  for s = 1, nstreams do
    local cursor = '0-0'
    for _ = 1, 16 do
      local r = redis.call('XAUTOCLAIM', KEYS[s], 'workers', consumer, lease_ms, cursor,
                           'COUNT', 1)
      cursor = r[1]
      for _, e in ipairs(r[2]) do
        if type(e) == 'table' then
          local res = try(KEYS[s], e[1], e[2], true)
          if type(res) == 'table' then return res end
        end
      end
      if cursor == '0-0' then break end
    end
  end
end

for s = 1, nstreams do
  local first = nil
  for _ = 1, 64 do
    local r = redis.call('XREADGROUP', 'GROUP', 'workers', consumer, 'COUNT', 1,
                         'STREAMS', KEYS[s], '>')
    if not r then break end
    local e = r[1][2][1]
    local res, neweid = try(KEYS[s], e[1], e[2], false)
    if type(res) == 'table' then return res end
    if res == 'BANNED' then
      if first == nil then first = neweid elseif e[1] == first then break end
    end
  end
end

local last = redis.call('XREVRANGE', KEYS[#KEYS], '+', '-', 'COUNT', 1)
if last[1] then return last[1][1] end
return '0-0'
"""
)

HEARTBEAT = (
    PRELUDE
    + r"""
local j, tid, consumer, attempt, lease_ms = ARGV[3], ARGV[4], ARGV[5], ARGV[6], ARGV[7]
local jst = redis.call('HGET', K_job(j), 'state')
if not jst then return 'LOST' end
local t = redis.call('HMGET', K_task(j, tid), 'state', 'attempt', 'stream', 'entry')
if t[1] ~= 'running' or t[2] ~= attempt then return 'LOST' end
if TERMINAL[jst] then return 'CANCEL' end
redis.call('SET', K_lease(j, tid), consumer .. '|' .. attempt, 'PX', lease_ms)
redis.call('XCLAIM', t[3], 'workers', consumer, 0, t[4], 'JUSTID')
return 'OK'
"""
)

COMPLETE = (
    PRELUDE
    + r"""
local j, tid, attempt, result, secs, worker, bucket = ARGV[3], ARGV[4], ARGV[5], ARGV[6],
  ARGV[7], ARGV[8], ARGV[9]
local nc = tonumber(ARGV[10])
local jk, tk = K_job(j), K_task(j, tid)
local jst = redis.call('HGET', jk, 'state')
local t = redis.call('HMGET', tk, 'state', 'attempt', 'stream', 'entry', 'kind', 'index',
                     'cost', 'result')
if (not jst) or (not t[1]) then return 'CANCELED' end
if t[2] ~= attempt then
  redis.call('HINCRBY', ns .. ':metrics', 'stale_rejected', 1)
  return 'STALE'
end
if t[1] == 'done' then
  if t[8] == result then return 'DUPLICATE' end
  return 'STALE'
end
if t[1] ~= 'running' then return 'CANCELED' end
drop_entry(t[3], t[4])
redis.call('DEL', K_lease(j, tid))
redis.call('HINCRBY', jk, 'running', -1)
if TERMINAL[jst] then redis.call('HSET', tk, 'state', 'dropped'); return 'CANCELED' end
redis.call('HSET', tk, 'state', 'done', 'result', result, 'seconds', secs)
local kind, idx = t[5], t[6]
if kind == 'u' then
  redis.call('HINCRBY', jk, 'units_done', 1)
  redis.call('SADD', jk .. ':done:u', idx)
  redis.call('HINCRBYFLOAT', jk, 'cost_done', t[7] or '1')
  for i = 0, nc - 1 do
    redis.call('HINCRBYFLOAT', jk, 'c:' .. ARGV[11 + 2 * i], ARGV[12 + 2 * i])
  end
elseif kind == 'b' then
  redis.call('HINCRBY', jk, 'bootstrap_done', 1)
  redis.call('SADD', jk .. ':done:b', idx)
else
  redis.call('HSET', jk, 'norm', result)
end
for i = 11 + 2 * nc, #ARGV, 2 do redis.call('HSET', jk, ARGV[i], ARGV[i + 1]) end
local wk = ns .. ':worker:' .. worker
if redis.call('EXISTS', wk) == 1 then redis.call('HINCRBY', wk, 'tasks_done', 1) end
local mk = ns .. ':metrics'
redis.call('HINCRBY', mk, 'tasks_done', 1)
redis.call('HINCRBYFLOAT', mk, 'task_seconds_sum', secs)
redis.call('HINCRBY', mk, 'task_seconds_count', 1)
redis.call('HINCRBY', mk, 'task_seconds_le:' .. bucket, 1)
emit('type', 'task_done', 'job', j, 'tid', tid, 'kind', kind, 'index', idx,
     'attempt', attempt, 'result', result)
return 'OK'
"""
)

FAIL = (
    PRELUDE
    + r"""
local j, tid, attempt, worker, err, fatal = ARGV[3], ARGV[4], ARGV[5], ARGV[6], ARGV[7],
  ARGV[8] == '1'
local max_att = tonumber(ARGV[9])
local jk, tk = K_job(j), K_task(j, tid)
local jst = redis.call('HGET', jk, 'state')
local t = redis.call('HMGET', tk, 'state', 'attempt', 'stream', 'entry')
if (not jst) or (not t[1]) then return 'CANCELED' end
if t[2] ~= attempt or t[1] ~= 'running' then return 'STALE' end
drop_entry(t[3], t[4])
redis.call('DEL', K_lease(j, tid))
redis.call('HINCRBY', jk, 'running', -1)
if TERMINAL[jst] then redis.call('HSET', tk, 'state', 'dropped'); return 'CANCELED' end
local fails = redis.call('HINCRBY', tk, 'failures', 1)
redis.call('HINCRBY', jk .. ':wfail', worker, 1)
redis.call('HSET', tk, 'error', err)
local wk = ns .. ':worker:' .. worker
if redis.call('EXISTS', wk) == 1 then redis.call('HINCRBY', wk, 'tasks_failed', 1) end
redis.call('HINCRBY', ns .. ':metrics', 'tasks_failed', 1)
emit('type', 'task_failed', 'job', j, 'tid', tid, 'error', err)
if fatal or fails >= max_att then
  redis.call('HSET', tk, 'state', 'failed')
  local msg = err
  if not fatal then msg = 'task ' .. tid .. ' failed ' .. fails .. ' times; last error: ' .. err end
  set_terminal(j, 'failed', msg)
  return 'JOB_FAILED'
end
push_entry(j, tid, tk)
ring()
return 'RETRY'
"""
)

RELEASE = (
    PRELUDE
    + r"""
local j, tid, attempt = ARGV[3], ARGV[4], ARGV[5]
local jk, tk = K_job(j), K_task(j, tid)
local jst = redis.call('HGET', jk, 'state')
local t = redis.call('HMGET', tk, 'state', 'attempt', 'stream', 'entry')
if (not jst) or (not t[1]) then return 'CANCELED' end
if t[2] ~= attempt or t[1] ~= 'running' then return 'STALE' end
drop_entry(t[3], t[4])
redis.call('DEL', K_lease(j, tid))
redis.call('HINCRBY', jk, 'running', -1)
if TERMINAL[jst] then redis.call('HSET', tk, 'state', 'dropped'); return 'CANCELED' end
push_entry(j, tid, tk)
ring()
return 'OK'
"""
)

ENQUEUE = (
    PRELUDE
    + r"""
local j, kind = ARGV[3], ARGV[4]
local jk = K_job(j)
local jst = redis.call('HGET', jk, 'state')
if (not jst) or TERMINAL[jst] then return -1 end
local stream = ns .. ':tasks:' .. (redis.call('HGET', jk, 'priority') or '5')
local added = 0
for i = 5, #ARGV, 2 do
  local tid = kind .. ARGV[i]
  local tk = K_task(j, tid)
  if redis.call('EXISTS', tk) == 0 then
    local eid = redis.call('XADD', stream, '*', 'job', j, 'tid', tid)
    redis.call('HSET', tk, 'kind', kind, 'index', ARGV[i], 'state', 'queued', 'attempt', 0,
               'failures', 0, 'entry', eid, 'stream', stream, 'cost', ARGV[i + 1])
    added = added + 1
  end
end
if added > 0 then ring() end
return added
"""
)

TRANSITION = (
    PRELUDE
    + r"""
local j, expect, new = ARGV[3], ARGV[4], ARGV[5]
local jk = K_job(j)
local jst = redis.call('HGET', jk, 'state')
if not jst then return 0 end
local ok = false
for s in string.gmatch(expect, '[^,]+') do if s == jst then ok = true end end
if not ok then return 0 end
for i = 6, #ARGV, 2 do redis.call('HSET', jk, ARGV[i], ARGV[i + 1]) end
if TERMINAL[new] then
  set_terminal(j, new, nil)
else
  redis.call('HSET', jk, 'state', new)
  emit('type', 'state', 'job', j, 'state', new)
end
return 1
"""
)

CANCEL = (
    PRELUDE
    + r"""
local j, err, state = ARGV[3], ARGV[4], ARGV[5]
local jst = redis.call('HGET', K_job(j), 'state')
if not jst then return false end
if TERMINAL[jst] then return jst end
if err == '' then err = nil end
set_terminal(j, state, err)
if state == 'canceled' then emit('type', 'canceled', 'job', j) end
return state
"""
)

DROP_QUEUED = (
    PRELUDE
    + r"""
local j, kind, keep_one = ARGV[3], ARGV[4], ARGV[5] == '1'
if not redis.call('HGET', K_job(j), 'state') then return 0 end
return purge(j, kind, keep_one)
"""
)

REQUEUE_DONE = (
    PRELUDE
    + r"""
local j, tid, reason = ARGV[3], ARGV[4], ARGV[5]
local jk, tk = K_job(j), K_task(j, tid)
local jst = redis.call('HGET', jk, 'state')
if (not jst) or TERMINAL[jst] then return 0 end
local t = redis.call('HMGET', tk, 'state', 'kind', 'index', 'cost')
if t[1] ~= 'done' then return 0 end
if t[2] == 'u' then
  redis.call('HINCRBY', jk, 'units_done', -1)
  redis.call('SREM', jk .. ':done:u', t[3])
  redis.call('HINCRBYFLOAT', jk, 'cost_done', -tonumber(t[4] or '1'))
elseif t[2] == 'b' then
  redis.call('HINCRBY', jk, 'bootstrap_done', -1)
  redis.call('SREM', jk .. ':done:b', t[3])
else
  redis.call('HDEL', jk, 'norm')
end
redis.call('HSET', tk, 'result', '', 'error', reason)
push_entry(j, tid, tk)
ring()
if jst == 'merging' then redis.call('HSET', jk, 'state', 'rendering') end
return 1
"""
)

LOCK = r"""
local cur = redis.call('GET', KEYS[1])
if cur == false or cur == ARGV[1] then
  redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
  return 1
end
return 0
"""

UNLOCK = r"""
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""
