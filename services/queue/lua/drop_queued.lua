-- ARGV: kind, keep_one ('1'). Drops the job's queued tasks of that kind (a time budget ran
-- out); returns how many.
if not redis.call('HGET', KJ, 'state') then return reply(0) end
return reply(purge(ARGV[1], ARGV[2] == '1'))
