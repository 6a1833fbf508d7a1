-- ARGV: tid, attempt, worker, error, fatal ('1'), max_attempts. RETRY (queued again),
-- JOB_FAILED (fatal, or its last attempt), STALE or CANCELED.
local tid, attempt, worker, err = ARGV[1], tonumber(ARGV[2]), ARGV[3], ARGV[4]
local fatal, max_att = ARGV[5] == '1', tonumber(ARGV[6])
local jst, t, why = fence(tid, attempt)
if why == 'NOT_RUNNING' then why = 'STALE' end
if why == 'STALE' then fenced(worker, true) end
if why then return reply(why) end
if not end_attempt(tid, t, jst) then return reply('CANCELED') end
redis.call('HINCRBY', KWF, worker, 1)
fx.w[worker] = {tasks_failed = 1}
metric('tasks_failed')
if fail_task(tid, t, err, fatal, max_att) then return reply('JOB_FAILED') end
push(tid, t)
return reply('RETRY')
