-- KEYS[1] lock; ARGV: owner. Release the lock if we still own it.
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
