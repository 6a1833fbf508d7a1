-- ARGV: worker, max_attempts. The worker's process died and was replaced under the same
-- id: its running tasks go back to the front of the queue now, instead of after their
-- lease. Each counts as a failed attempt of the task (a task that kills every process
-- that runs it still fails the job), but not against the worker, which is a new process.
-- Returns how many.
local worker, max_att, n = ARGV[1], tonumber(ARGV[2]), 0
local jst = redis.call('HGET', KJ, 'state')
if (not jst) or TERMINAL[jst] then return reply(0) end
for _, tid in ipairs(redis.call('ZRANGE', KL, 0, -1)) do
  local t = get_task(tid)
  if t and t.state == 'running' and t.worker == worker then
    redis.call('ZREM', KL, tid)
    redis.call('HINCRBY', KJ, 'running', -1)
    metric('leases_expired')
    n = n + 1
    local err = 'worker ' .. worker .. ' died (its process was replaced)'
    if fail_task(tid, t, err, false, max_att) then return reply(n) end
    push(tid, t, true)
  end
end
return reply(n)
