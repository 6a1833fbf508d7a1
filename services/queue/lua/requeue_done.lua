-- ARGV: tid, reason. A done task whose result was lost runs again: 1, or 0 if not done.
local tid, reason = ARGV[1], ARGV[2]
local jst = redis.call('HGET', KJ, 'state')
if (not jst) or TERMINAL[jst] then return reply(0) end
local t = get_task(tid)
if (not t) or t.state ~= 'done' then return reply(0) end
local kind, idx = string.sub(tid, 1, 1), string.sub(tid, 2)
if kind == 'u' then
  redis.call('HINCRBY', KJ, 'units_done', -1)
  redis.call('SREM', KDU, idx)
  redis.call('HINCRBYFLOAT', KJ, 'cost_done', -tonumber(t.cost or '1'))
elseif kind == 'b' then
  redis.call('HINCRBY', KJ, 'bootstrap_done', -1)
  redis.call('SREM', KDB, idx)
else
  redis.call('HDEL', KJ, 'norm')
end
t.result, t.error = '', reason
push(tid, t)
if jst == 'merging' then redis.call('HSET', KJ, 'state', 'rendering') end
return reply(1)
