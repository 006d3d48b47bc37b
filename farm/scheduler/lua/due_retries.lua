-- Jobs whose retry back-off is over. ARGV[3]: batch limit. Takes them off the
-- back-off index and returns those still queued (the caller publishes them).
local limit = tonumber(ARGV[3])
local ids = redis.call('ZRANGEBYSCORE', RETRIES, '-inf', NOW, 'LIMIT', 0, limit)
local due = {}
for _, id in ipairs(ids) do
  redis.call('ZREM', RETRIES, id)
  local k = jkey(id)
  if redis.call('HGET', k, 'state') == 'queued' then
    redis.call('HDEL', k, 'retry_at')
    due[#due + 1] = id
  end
end
return due
