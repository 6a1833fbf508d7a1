-- ARGV: tid, attempt, result, seconds, worker, latency bucket, n counts, then n
-- (name, value) pairs of unit counts, then (field, value) pairs for the job record.
-- Accepts a task's result once: OK, DUPLICATE (the same attempt and result again),
-- STALE (fenced: another attempt owns the task) or CANCELED.
local tid, attempt, result = ARGV[1], tonumber(ARGV[2]), ARGV[3]
local secs, worker, bucket, nc = ARGV[4], ARGV[5], ARGV[6], tonumber(ARGV[7])
local jst, t, why = fence(tid, attempt)
if why == 'STALE' then fenced(worker, true); return reply('STALE') end
if why == 'NOT_RUNNING' then
  if t.state == 'done' then
    if t.result == result then return reply('DUPLICATE') end
    fenced(worker, true)
    return reply('STALE')
  end
  return reply('CANCELED')
end
if why then return reply(why) end
if not end_attempt(tid, t, jst) then return reply('CANCELED') end
t.state, t.result, t.seconds = 'done', result, secs
put_task(tid, t)
local kind, idx = string.sub(tid, 1, 1), string.sub(tid, 2)
if kind == 'u' then
  redis.call('HINCRBY', KJ, 'units_done', 1)
  redis.call('SADD', KDU, idx)
  redis.call('HINCRBYFLOAT', KJ, 'cost_done', t.cost or '1')
  for i = 0, nc - 1 do
    redis.call('HINCRBYFLOAT', KJ, 'c:' .. ARGV[8 + 2 * i], ARGV[9 + 2 * i])
  end
elseif kind == 'b' then
  redis.call('HINCRBY', KJ, 'bootstrap_done', 1)
  redis.call('SADD', KDB, idx)
elseif kind == 'p' then
  redis.call('HINCRBY', KJ, 'pilot_done', 1)
elseif kind == 'c' then
  redis.call('HSET', KJ, 'choice', result)
else
  redis.call('HSET', KJ, 'norm', result)
end
for i = 8 + 2 * nc, #ARGV, 2 do redis.call('HSET', KJ, ARGV[i], ARGV[i + 1]) end
fx.w[worker] = {tasks_done = 1}
metric('tasks_done'); metric('task_seconds_sum', tonumber(secs))
metric('task_seconds_count'); metric('task_seconds_le:' .. bucket)
emit({type = 'task_done', tid = tid, kind = kind, index = idx, attempt = tostring(attempt),
      result = result})
return reply('OK')
