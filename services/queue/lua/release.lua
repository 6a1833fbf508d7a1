-- ARGV: tid, attempt. Hands a running task back (a worker shutting down) without counting
-- a failure: OK, STALE or CANCELED.
local tid, attempt = ARGV[1], tonumber(ARGV[2])
local jst, t, why = fence(tid, attempt)
if why == 'NOT_RUNNING' then why = 'STALE' end
if why then return reply(why) end
if not end_attempt(tid, t, jst) then return reply('CANCELED') end
push(tid, t)
return reply('OK')
