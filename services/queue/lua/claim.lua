-- ARGV: consumer, worker, lease_ms, reclaim ('1'), max_attempts, ban_after, nonce.
-- First an expired lease of this job (the holder stopped renewing it: a failure of that
-- attempt), then the head of the job's queue. Returns OK with the task, EMPTY, BANNED or
-- GONE (no such job, or it is over).
local consumer, worker = ARGV[1], ARGV[2]
local lease_ms, reclaim = tonumber(ARGV[3]), ARGV[4] == '1'
local max_att, ban_after = tonumber(ARGV[5]), tonumber(ARGV[6])
local nonce = ARGV[7] or ''
local jst = redis.call('HGET', KJ, 'state')
if (not jst) or TERMINAL[jst] then fx.ready = 'rem'; return reply('GONE') end
local now = now_ms()

-- The same claim again (its reply was lost, and the client sent it once more): the task
-- it took, with a fresh lease, if that attempt still runs. A second task would be leased
-- to nobody until its lease ran out, and then count as a failure of this worker.
if nonce ~= '' then
  local n, tid, att = string.match(redis.call('HGET', KC, consumer) or '', '^(.-)|(.-)|(%d+)$')
  local t = n == nonce and get_task(tid)
  if t and t.state == 'running' and t.attempt == tonumber(att) then
    redis.call('ZADD', KL, now + lease_ms, tid)
    return reply('OK', {job = JOB, tid = tid, attempt = t.attempt})
  end
end

local banned = tonumber(redis.call('HGET', KWF, worker) or '0') >= ban_after

local function take(tid, t)
  t.attempt = (t.attempt or 0) + 1
  t.state, t.worker, t.consumer, t.claimed_at = 'running', worker, consumer, fstr(now)
  put_task(tid, t)
  redis.call('ZADD', KL, now + lease_ms, tid)
  redis.call('HINCRBY', KJ, 'running', 1)
  if nonce ~= '' then redis.call('HSET', KC, consumer, nonce .. '|' .. tid .. '|' .. t.attempt) end
  return reply('OK', {job = JOB, tid = tid, attempt = t.attempt})
end

if reclaim then
  for _ = 1, 16 do
    local e = redis.call('ZRANGEBYSCORE', KL, '-inf', now, 'LIMIT', 0, 1)[1]
    if not e then break end
    redis.call('ZREM', KL, e)
    local t = get_task(e)
    if t and t.state == 'running' then
      redis.call('HINCRBY', KJ, 'running', -1)
      metric('leases_expired')
      local prev = t.worker or ''
      redis.call('HINCRBY', KWF, prev, 1)
      local err = 'lease expired: worker ' .. prev .. ' stopped renewing it'
      if fail_task(e, t, err, false, max_att) then return reply('JOB_FAILED') end
      if banned then push(e, t) else return take(e, t) end
    end
  end
end
if banned then return reply('BANNED') end
while true do
  local e = redis.call('LPOP', KQ)
  if not e then break end
  local tid, entry = string.match(e, '^(.-)|(%d+)$')
  local t = tid and get_task(tid)
  if t and t.state == 'queued' and tostring(t.entry) == entry then
    redis.call('HINCRBY', KJ, 'queued', -1)
    return take(tid, t)
  end
end
if tonumber(redis.call('HGET', KJ, 'running') or '0') <= 0 then fx.ready = 'rem' end
return reply('EMPTY')
