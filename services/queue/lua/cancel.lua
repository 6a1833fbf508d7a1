-- ARGV: error ('' = none), state (canceled or failed). Ends a job: its queued tasks are
-- dropped, running ones are told to stop at their next heartbeat. Returns the final state.
local err, state = ARGV[1], ARGV[2]
local jst = redis.call('HGET', KJ, 'state')
if not jst then return reply(false) end
if TERMINAL[jst] then return reply(jst) end
if err == '' then err = nil end
set_terminal(state, err)
if state == 'canceled' then emit({type = 'canceled'}) end
return reply(state)
