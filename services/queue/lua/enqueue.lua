-- ARGV: kind, then (index, cost) pairs. Creates the tasks that don't exist yet, queued in
-- the order given. Returns the number added, or -1 if the job is gone or over.
local kind = ARGV[1]
local jst = redis.call('HGET', KJ, 'state')
if (not jst) or TERMINAL[jst] then return reply(-1) end
local added = 0
for i = 2, #ARGV, 2 do
  local tid = kind .. ARGV[i]
  if redis.call('HEXISTS', KT, tid) == 0 then
    push(tid, {index = tonumber(ARGV[i]), attempt = 0, failures = 0, cost = ARGV[i + 1],
               entry = 0, result = '', error = ''})
    added = added + 1
  end
end
return reply(added)
