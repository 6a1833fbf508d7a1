-- ARGV: tid, attempt, lease_ms, worker. OK renews the lease; LOST: another attempt owns
-- the task (or the job is gone); CANCEL: the job is over, stop now.
local tid, attempt, lease_ms, worker = ARGV[1], tonumber(ARGV[2]), tonumber(ARGV[3]), ARGV[4]
local jst = redis.call('HGET', KJ, 'state')
local t = jst and get_task(tid)
if (not t) or t.state ~= 'running' or t.attempt ~= attempt then
  if t then fenced(worker, false) end
  return reply('LOST')
end
if TERMINAL[jst] then return reply('CANCEL') end
redis.call('ZADD', KL, 'XX', now_ms() + lease_ms, tid)
return reply('OK')
