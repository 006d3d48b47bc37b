-- Move jobs to 'queued'. ARGV[3]: allowed source states, comma separated;
-- ARGV[4]: '1' to clear the failure history (a requeue by a person); ARGV[5]: who
-- asked ('' for the farm itself), recorded in the event and the job; then job ids.
-- Returns the ids that moved (the caller publishes their Celery messages).
local allowed = {}
for s in string.gmatch(ARGV[3], '[^,]+') do allowed[s] = true end
local reset = ARGV[4] == '1'
local who = ARGV[5]
local moved = {}
for i = 6, #ARGV do
  local id = ARGV[i]
  local k = jkey(id)
  local j = redis.call('HMGET', k, 'state', 'run', 'group')
  if j[1] and allowed[j[1]] then
    if j[1] == 'excluded' then
      -- A person's requeue ends the exclusion: the operator's record goes first (a
      -- control key, refused to a worker's password before this job changed).
      redis.call('HDEL', xkey(j[2]), id)
      redis.call('HSET', k, 'excluded', '0')
    end
    if reset then
      redis.call('HSET', k, 'content_failures', 0, 'infra_failures', 0)
      redis.call('HDEL', k, 'failure_class', 'message', 'flag', 'finished_at', 'stop_reason',
        'stop_frame')
    end
    redis.call('HSET', k, 'queued_at', NOW)
    redis.call('HDEL', k, 'retry_at') -- a person's requeue does not wait for a back-off
    redis.call('ZREM', RETRIES, id)
    move(id, j[2], j[3], j[1], 'queued')
    if who ~= '' then redis.call('HSET', k, 'requeued_by', who, 'requeued_at', NOW) end
    event(j[2], id, 'queued', {'from', j[1], 'to', 'queued', 'reset', reset and '1' or '0',
      'by', who})
    moved[#moved + 1] = id
  end
end
return moved
