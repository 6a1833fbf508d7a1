-- ARGV: expected states (comma separated), new state, then (field, value) pairs.
-- Compare-and-set of the job's state: 1 if it moved, 0 if it was not in an expected one.
local expect, new = ARGV[1], ARGV[2]
local jst = redis.call('HGET', KJ, 'state')
if not jst then return reply(0) end
local ok = false
for s in string.gmatch(expect, '[^,]+') do if s == jst then ok = true end end
if not ok then return reply(0) end
for i = 3, #ARGV, 2 do redis.call('HSET', KJ, ARGV[i], ARGV[i + 1]) end
if TERMINAL[new] then
  set_terminal(new, nil)
else
  redis.call('HSET', KJ, 'state', new)
  emit({type = 'state', state = new})
end
return reply(1)
