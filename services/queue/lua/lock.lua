-- KEYS[1] lock; ARGV: owner, ttl_ms. Take or renew a lock: 1, or 0 if another owns it.
local cur = redis.call('GET', KEYS[1])
if cur == false or cur == ARGV[1] then
  redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
  return 1
end
return 0
