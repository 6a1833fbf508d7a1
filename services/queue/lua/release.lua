-- ARGV: tid, attempt, worker. Hands a running task back (a worker shutting down) without counting
-- a failure: OK, STALE or CANCELED.
local tid, attempt, worker = ARGV[1], tonumber(ARGV[2]), ARGV[3]
local jst, t, why = fence(tid, attempt)
if why == 'NOT_RUNNING' then why = 'STALE' end
if why == 'STALE' then fenced(worker, true) end
if why then return reply(why) end
if not end_attempt(tid, t, jst) then return reply('CANCELED') end
push(tid, t)
return reply('OK')
